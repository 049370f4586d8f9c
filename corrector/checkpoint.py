"""A trained verifier on disk: Orbax state + a JSON that says how to rebuild it.

    <dir>/verifier.json   {"model": registered name, "config": its Config fields, "normalization":
                           {"mean", "std"} (123 each, also inside the state), "sample_every", and what
                           training chose on validation: "threshold", "gate" (tau, k, cooldown, interval)}
    <dir>/state/          Orbax StandardCheckpointer of `nnx.state(model)` (weights + normalisation)

    save(dir, model, "gru", {"threshold": 0.41, "gate": {...}})
    model, meta = load(dir)              # dir: the checkpoint, or the run folder above it
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
from flax import nnx

from corrector import verifiers

META = "verifier.json"
STATE = "state"


def save(directory: str, model, name: str, meta: dict | None = None) -> str:
    """Writes (or replaces) a checkpoint of `model`, registered as `name`. Returns the directory."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)  # Orbax wants absolute paths
    os.makedirs(directory, exist_ok=True)
    state_dir = os.path.join(directory, STATE)
    if os.path.exists(state_dir):
        shutil.rmtree(state_dir)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(state_dir, nnx.state(model))
    ckptr.wait_until_finished()
    enc = model.encoder
    info = {"model": name, "config": dataclasses.asdict(model.cfg),
            "normalization": {"mean": np.asarray(enc.mean[...]).tolist(), "std": np.asarray(enc.std[...]).tolist()},
            **(meta or {})}
    with open(os.path.join(directory, META), "w") as f:
        json.dump(info, f, indent=1)
    return directory


def resolve(directory: str) -> str:
    """A checkpoint folder, or a `train.verifier` run folder holding one in `checkpoint/`."""
    inner = os.path.join(directory, "checkpoint")
    if not os.path.exists(os.path.join(directory, META)) and os.path.exists(os.path.join(inner, META)):
        return inner
    return directory


def read_meta(directory: str) -> dict:
    path = os.path.join(resolve(directory), META)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no verifier checkpoint at {directory!r} ({path} does not exist); train one with "
                                f"`python -m train.verifier --data DIR --out RUN` and pass RUN/checkpoint")
    with open(path) as f:
        return json.load(f)


def load(directory: str):
    """-> (model with the saved weights and normalisation, meta dict from verifier.json)."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(resolve(directory))
    meta = read_meta(directory)
    state_dir = os.path.join(directory, STATE)
    if not os.path.isdir(state_dir):
        raise FileNotFoundError(f"{state_dir} is missing: the checkpoint at {directory!r} is incomplete; retrain it")
    model = verifiers.make(meta["model"], **meta["config"])
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, nnx.state(model))
    nnx.update(model, ocp.StandardCheckpointer().restore(state_dir, abstract))
    return model, meta
