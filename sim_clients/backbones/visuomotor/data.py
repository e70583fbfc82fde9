"""The training set of the visuomotor backbone: the training demonstrations (the same seeds as
`reguide-sim record`) and as many perturbed ones (`record.Perturbation`, DART: disturbed
executions labelled with the demonstrator's corrections, from initial states of their own),
rendered, resized once to the network's resolution and cached.

Per frame it keeps exactly what the policy will be served: both camera images, openpi's LIBERO
state and the prompt, with the next H demonstrated actions as the target (the last action
repeated past a demonstration's end), and one training-only target the policy is never served:
where the object it is working on is, relative to the hand (`referent_offsets`). A held-out share
of each task's unperturbed demonstrations (the last ones) is the validation split, so that its
loss is measured on the demonstrator's own paths.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing as mp
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...demonstrator import VERSION as DEMONSTRATOR
from ...progress import bar
from ...record import Demo, Perturbation, demonstrations
from ...tasks import Task
from .model import resize

CACHE = "dataset.npz"


@dataclass
class FrameSet:
    """Frames of the training demonstrations, in task order, then demonstration, then time."""

    images: np.ndarray      # (N, 2, S, S, 3) uint8: agent view, wrist
    states: np.ndarray      # (N, 8) float32
    chunks: np.ndarray      # (N, H, 7) float32
    prompt: np.ndarray      # (N,) int: index into `prompts`
    demo: np.ndarray        # (N,) int: running demonstration number
    val: np.ndarray         # (N,) bool: frame of a held-out demonstration
    prompts: tuple[str, ...]
    manifest: dict
    referents: np.ndarray | None = None   # (N, 3) float32: `referent_offsets` (None: not recorded)

    def __len__(self) -> int:
        return len(self.states)

    def save(self, path: Path) -> None:
        tmp = Path(path).with_suffix(".tmp.npz")
        np.savez(tmp, images=self.images, states=self.states, chunks=self.chunks, prompt=self.prompt,
                 demo=self.demo, val=self.val, prompts=np.asarray(self.prompts),
                 manifest=np.asarray(json.dumps(self.manifest)),
                 **({} if self.referents is None else {"referents": self.referents}))
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> FrameSet:
        with np.load(path) as z:
            return FrameSet(z["images"], z["states"], z["chunks"], z["prompt"], z["demo"], z["val"],
                            tuple(str(p) for p in z["prompts"]), json.loads(str(z["manifest"])),
                            z["referents"] if "referents" in z else None)


def manifest(tasks: list[Task], per_task: int, image_size: int, horizon: int, val_fraction: float,
             perturbed: int = 0, perturb: Perturbation | None = None) -> dict:
    """What a cached frame set was built from, the demonstrator's version included (a cache is
    reused only for the same)."""
    out = {"tasks": [t.name for t in tasks], "per_task": per_task, "image_size": image_size,
           "horizon": horizon, "val_fraction": val_fraction, "demonstrator": DEMONSTRATOR, "referents": True}
    if perturbed:
        out |= {"perturbed_per_task": perturbed, "perturbation": asdict(perturb or Perturbation())}
    return out


def referent_offsets(demo: Demo) -> np.ndarray:
    """(T, 3) [m]: the centre of the object of the clause in progress minus the TCP, at each step
    of a demonstration. Its clauses are done in order, and one is over when the hand opens after
    closing (a push's closed hand opens only at the end). This is a training target only, an
    auxiliary one (`train.TrainConfig.referent_weight`): recorded demonstrations carry their
    objects' poses (LIBERO's and robomimic's files do), a served policy never sees them."""
    names = [e["name"] for e in demo.entities]
    grip = demo.actions[:, 6]
    released = np.r_[0, np.cumsum((grip[1:] < 0) & (grip[:-1] > 0))]
    objects = [names.index(c["object"]) for c in demo.clauses]
    which = np.asarray(objects)[np.minimum(released, len(objects) - 1)]
    return demo.obs["entity_pos"][np.arange(len(grip)), which] - demo.obs["ee_pos"]


def _task_frames(job: tuple) -> dict:
    """One task's demonstrations as resized frames (run in a worker process)."""
    import torch

    torch.set_num_threads(1)
    task, index, per_task, image_size, horizon, perturbed, perturb = job
    out = {k: [] for k in ("images", "states", "chunks", "referents", "k")}
    clean = demonstrations([task], per_task, images=True, first_index=index)
    disturbed = demonstrations([task], perturbed, images=True, first_index=index, perturb=perturb) if perturbed else ()
    for k, d in enumerate(itertools.chain(clean, disturbed)):
        T = len(d.actions)
        padded = np.concatenate([d.actions, np.repeat(d.actions[-1:], horizon, axis=0)]).astype(np.float32)
        out["images"].append(np.stack([resize(d.obs["agentview_rgb"], image_size),
                                       resize(d.obs["eye_in_hand_rgb"], image_size)], axis=1))
        out["states"].append(d.obs["state"].astype(np.float32))
        out["chunks"].append(np.stack([padded[t:t + horizon] for t in range(T)]))
        out["referents"].append(referent_offsets(d).astype(np.float32))
        out["k"].append(np.full(T, k))
    return {k: np.concatenate(v) for k, v in out.items()} | {"task": index}


def build(tasks: list[Task], per_task: int, image_size: int, horizon: int, val_fraction: float = 0.1,
          workers: int = 2, perturbed: int = 0, perturb: Perturbation | None = None) -> FrameSet:
    """Render the demonstrations of `tasks` (task `i` with the seeds `record` gives the i-th
    task), and `perturbed` perturbed ones a task, in `workers` processes."""
    perturb = perturb or Perturbation()
    jobs = [(t, i, per_task, image_size, horizon, perturbed, perturb) for i, t in enumerate(tasks)]
    parts = render(_task_frames, jobs, workers, "rendering the demonstrations of each task")
    return assemble(parts, per_task, perturbed, val_fraction, tuple(t.instruction for t in tasks),
                    manifest(tasks, per_task, image_size, horizon, val_fraction, perturbed, perturb))


def render(task_frames, jobs: list[tuple], workers: int, label: str) -> list[dict]:
    """`task_frames(job)` for every job in `workers` spawned processes, with a progress bar; the
    parts in task order (each part's ``task``)."""
    parts = []
    with mp.get_context("spawn").Pool(max(1, min(workers, len(jobs)))) as pool, bar(len(jobs), label) as shown:
        for part in pool.imap_unordered(task_frames, jobs):
            parts.append(part)
            shown.update()
    return sorted(parts, key=lambda p: p["task"])


def assemble(parts: list[dict], per_task: int, extra: int, val_fraction: float, prompts: tuple[str, ...],
             made_from: dict) -> FrameSet:
    """One frame set from the tasks' parts (``images``, ``states``, ``chunks``, ``referents`` where
    every part has them, and ``k``, the demonstration's number in its task: `per_task` of the
    demonstrator's own, then `extra` more); the last `val_fraction` of each task's own
    demonstrations are the validation split."""
    n_val = max(1, round(per_task * val_fraction)) if per_task >= 2 else 0
    copied = ("images", "states", "chunks") + (("referents",) if all("referents" in p for p in parts) else ())
    fields = {k: [] for k in (*copied, "prompt", "demo", "val")}
    for j, p in enumerate(parts):
        for key in copied:
            fields[key].append(p[key])
        fields["prompt"].append(np.full(len(p["k"]), j))
        fields["demo"].append(j * (per_task + extra) + p["k"])
        fields["val"].append((p["k"] >= per_task - n_val) & (p["k"] < per_task))
    return FrameSet(**{k: np.concatenate(v) for k, v in fields.items()}, prompts=prompts, manifest=made_from)


def cached(path: Path, wanted: dict, make) -> FrameSet:
    """The frame set at `path` if it was built as `wanted` (a `manifest`), else `make()`, saved there."""
    path = Path(path)
    if path.exists():
        frames = FrameSet.load(path)
        if frames.manifest == wanted:
            return frames
    frames = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    frames.save(path)
    return frames
