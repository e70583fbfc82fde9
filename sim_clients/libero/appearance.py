"""The frames the proxy's segmenter is fitted on for openpi's LIBERO example (``reguide-libero
frames``): LIBERO demonstration files (``reguide-libero record``'s, or LIBERO's own datasets)
replayed state by state in LIBERO's simulator, each chosen frame's agent view rendered and sent
as the example sends it (`client.policy_image`: a half turn, ``resize_with_pad`` to 224), the
client profile's flip undone, and its pixels labelled by the entities' boxes where the replay
puts them, projected through the simulator's own agent-view camera of that scene (LIBERO-Object's
floor scenes place it elsewhere than the table scenes); the hand's box at the replayed tool pose
counts neither way. The frames go to a frames file (`proxy.derive.fitting`), which
``reguide-proxy fit-detector`` fits on in the proxy's environment (this one has no PyTorch).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from proxy.derive.fitting import declared, frame, write_frames

from ..progress import bar


def write(paths: list[Path], out: Path, profile, per_demo: int) -> dict:
    """Replay every demonstration of `paths`, `per_demo` frames each (the first included), and
    write the frames file `out`; returns a summary."""
    import h5py

    from .client import policy_image
    from .dataset import problem_file, read_libero
    from .world import LiberoWorld

    demos = {p: read_libero(p) for p in paths}   # the recorded boxes, frame by frame
    labels = declared([d for ds in demos.values() for d in ds])
    frames = []
    with bar(sum(len(ds) for ds in demos.values()) * per_demo, "rendering the demonstrations") as progress:
        for path, ds in demos.items():
            with h5py.File(path, "r") as f:
                bddl = problem_file(path, str(f["data"].attrs["bddl_file_name"]))
                raw = {d.id: (f["data"][d.id]["states"][()], f["data"][d.id].attrs.get("model_file")) for d in ds}
            world = LiberoWorld(bddl)
            try:
                for demo in ds:
                    states, model = raw[demo.id]
                    if isinstance(model, str):
                        world.reset_from_xml(model, states[0])
                    else:
                        world.reset(states[0], 0)
                    support = world.surface_top()
                    for k, t in enumerate(np.linspace(0, len(states) - 1, per_demo).astype(int)):
                        world.set_state(states[t])
                        sent = policy_image(world.images()["agentview"])
                        rgb = profile.image("base", sent)
                        camera = _camera(world, rgb.shape[0])
                        pos, quat, _ = world.tcp()
                        frames.append(frame(demo, int(t), rgb, camera, support, pos, quat, profile.hand_box,
                                            labels, first=k == 0))
                        progress.update()
            finally:
                world.close()
    write_frames(out, frames, labels)
    return {"frames": len(frames), "demos": sum(len(ds) for ds in demos.values()), "labels": [x.name for x in labels]}


def _camera(world, side: int):
    """The agent-view camera of the world's current scene, at the sent image's side (a square
    render of LIBERO's, resized without padding: the same pinhole at that size)."""
    from perception.camera import Camera

    return Camera.from_mujoco(world.model, world.data, "agentview", side, side)
