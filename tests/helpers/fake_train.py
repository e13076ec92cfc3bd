"""A stand-in for ``triags.app.pipeline.run_pipeline`` (dependency injection in the suite
tests): writes a run directory whose mesh is the fixture sphere pushed out by ``0.01 * scan``
normalised units (0.2 mm per scan id at the fixtures' 20 mm/unit), and counts its calls. A scene
folder holding a file ``FAIL`` makes it raise, one holding ``KILL`` makes its process die by
SIGKILL (as the OOM killer does).

The CLI test names it by path, ``--train-fn tests.helpers.fake_train:fake_pipeline``, and the
suite's worker processes unpickle it by that module path."""

import json
import os
import re
import signal

from tests.helpers.eval_scenes import DTU_RADIUS, write_mesh
from triags.eval import fixtures


def fake_pipeline(
    scene_path,
    out_dir,
    *,
    method="triags",
    preset="auto",
    iterations=None,
    downscale=None,
    eval_split=None,
    device=None,
    resume=False,
    mesh=True,
    overrides=None,
    progress=True,
):
    name = os.path.basename(os.path.normpath(scene_path))
    if os.path.isfile(os.path.join(scene_path, "FAIL")):
        raise RuntimeError(f"simulated crash in {name}")
    if os.path.isfile(os.path.join(scene_path, "BIGFAIL")):  # a row larger than a pipe buffer
        raise RuntimeError("x" * 300_000)
    if os.path.isfile(os.path.join(scene_path, "KILL")):
        print(f"training {name} until the kill", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    scan = int(re.search(r"\d+", name).group())
    os.makedirs(out_dir, exist_ok=True)
    k = (overrides or {}).get("tggc", {}).get("k", 0)
    V, F = fixtures.sphere_mesh(DTU_RADIUS + 0.01 * scan + 0.001 * k, resolution=60)
    write_mesh(os.path.join(out_dir, "mesh.ply"), V, F)
    metrics = {
        "scene": name,
        "method": method,
        "preset": preset,
        "device": device,
        "downscale": downscale,
        "iterations": iterations,
        "resume": resume,
    }
    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f)
    with open(os.path.join(os.path.dirname(os.path.normpath(out_dir)), "calls.log"), "a") as f:
        f.write(name + "\n")
    return metrics
