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
`KAPPA` (0.25, the kappa_p mined from the expert's own demonstrations). It keeps one expert per
episode, so the chunk must be executed whole (serve it with ``--chunk`` equal to the client's
``--replan-steps``).

    .venv/bin/python -m sim_clients.libero.scripted --port 8000 --chunk 5   # needs openpi-server
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from .expert import POS_SCALE, Expert

KEY = "diagnostic/libero"
KAPPA = 0.25


class ScriptedPolicy:
    def __init__(self, chunk: int = 5) -> None:
        self.chunk = chunk
        self.experts: dict[str, Expert] = {}

    @property
    def metadata(self) -> dict:
        return {"policy": "libero-scripted", "chunk": self.chunk}

    def infer(self, obs: dict) -> dict:
        d = obs.get(KEY)
        if not isinstance(d, dict):
            raise ValueError(f"the scripted LIBERO policy needs {KEY} in the observation (the client's --diagnostic)")
        expert = self.experts.setdefault(str(d["episode"]), Expert(dest_inside=d["relation"] == "in"))
        tcp = np.asarray(d["tcp"], dtype=float)
        obj = tuple(np.asarray(v, dtype=float) for v in d["object"])
        dest = tuple(np.asarray(v, dtype=float) for v in d["destination"])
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
