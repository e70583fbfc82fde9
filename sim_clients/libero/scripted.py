"""A scripted LIBERO policy for the guidance's checks, served by openpi's own server.

It is the expert (`expert.Expert`) run on the simulator's boxes, which the LIBERO client sends
under ``diagnostic/libero`` when asked (``--diagnostic habitual`` or ``instructed``), and which
the proxy relays upstream untouched as it relays every key outside ``reguide/*``:

* ``habitual``: the referents of the cell's anchor task in the cell's scene
  (`cells.habitual_goal`), a stand-in for a VLA that binds to its training task and replays it
  (the paper's hypothesis, not evidence about learned policies);
* ``instructed``: the cell's own referents, a policy that does what it is told.

Its chunk is the expert's next `chunk` actions, rolled out on the TCP moved by each command as
LIBERO's controller moves it: a unit command is 5 cm, of which a step realises the tracking gain
`KAPPA` (0.25, the kappa_p mined from the expert's own demonstrations). A goal of several
placements (LIBERO-10's two-clause tasks) is made in its order: the next starts once the
current one holds and the hand has let go (or it held before the hand set out). It keeps one
expert per episode (an episode id seen again at an earlier step starts afresh), so the chunk must
be executed whole (serve it with ``--chunk`` equal to the client's ``--replan-steps``).

    .venv/bin/python -m sim_clients.libero.scripted --port 8000 --chunk 5   # needs openpi-server
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from ..errors import SimInputError
from .expert import POS_SCALE, Expert

KEY = "diagnostic/libero"
KAPPA = 0.25
NEXT_AFTER = ("approach", "retreat", "done")   # phases in which a placement that holds hands over to the next


class ScriptedPolicy:
    def __init__(self, chunk: int = 5) -> None:
        self.chunk = chunk
        self.experts: dict[str, tuple[int, Expert, int]] = {}   # episode -> (placement under way, its expert, step)

    @property
    def metadata(self) -> dict:
        return {"policy": "libero-scripted", "chunk": self.chunk}

    def infer(self, obs: dict) -> dict:
        d = obs.get(KEY)
        if not isinstance(d, dict):
            raise SimInputError(f"the scripted LIBERO policy needs {KEY} in the observation (the client's "
                                "--diagnostic)")
        clauses = d["clauses"]
        if not clauses:
            raise SimInputError(f"{KEY} has no placement to make")
        step = int(d.get("step", 0))
        k, expert, last = self.experts.get(str(d["episode"]), (-1, None, -1))
        if step <= last:   # the same id again from its start (another run): a new episode
            k = -1
        while k < 0 or (k + 1 < len(clauses) and clauses[k]["holds"] and expert.phase in NEXT_AFTER):
            k += 1   # the first placement, or the next once this one holds and the hand has let go
            expert = Expert(dest_inside=clauses[k]["relation"] == "in")
        self.experts[str(d["episode"])] = (k, expert, step)
        tcp = np.asarray(d["tcp"], dtype=float)
        obj = tuple(np.asarray(v, dtype=float) for v in clauses[k]["object"])
        dest = tuple(np.asarray(v, dtype=float) for v in clauses[k]["destination"])
        rows = []
        for _ in range(self.chunk):
            action = expert.step(tcp, obj, dest)
            rows.append(action)
            tcp = tcp + action[:3] * POS_SCALE * KAPPA
        return {"actions": np.asarray(rows)}

    def reset(self) -> None:
        self.experts.clear()


def main(argv: list[str] | None = None) -> None:
    from openpi_server import WebsocketPolicyServer

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--chunk", type=int, default=5)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    policy = ScriptedPolicy(args.chunk)
    WebsocketPolicyServer(policy, host=args.host, port=args.port, metadata=policy.metadata).serve_forever()


if __name__ == "__main__":
    main()
