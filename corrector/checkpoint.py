"""A trained verifier on disk: Orbax state + a JSON that says how to rebuild it.

    <dir>/verifier.json   {"model": registered name, "config": its Config fields, "normalization":
                           {"mean", "std"} (123 each, also inside the state), "sample_every", and what
                           training chose on validation: "threshold", "gate" (tau, k, cooldown, interval)}
    <dir>/state/          Orbax StandardCheckpointer of `nnx.state(model)` (weights + normalisation)

    save(dir, model, "gru", {"threshold": 0.41, "gate": {...}})
    model, meta = load(dir)              # dir: the checkpoint, or the run folder above it
    model, meta = load(dir, allow_modules=("mypkg.verifiers",))   # "model": "mypkg.verifiers:lstm"

A checkpoint is data: "model" selects a registered variant and never imports code by itself. A
variant in the caller's own module loads once the caller has imported that module or names it in
`allow_modules` (see `verifiers.get`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Iterable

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
    info = {
        "model": name,
        "config": dataclasses.asdict(model.cfg),
        "normalization": {"mean": np.asarray(enc.mean[...]).tolist(), "std": np.asarray(enc.std[...]).tolist()},
        **(meta or {}),
    }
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
        raise FileNotFoundError(
            f"no verifier checkpoint at {directory!r} ({path} does not exist); train one with "
            f"`python -m train.verifier --data DIR --out RUN` and pass RUN/checkpoint"
        )
    with open(path) as f:
        return json.load(f)


def load(directory: str, *, allow_modules: Iterable[str] = ()):
    """-> (model with the saved weights and normalisation, meta dict from verifier.json).

    `allow_modules`: modules the caller trusts to be imported if verifier.json's "model" names one
    (`package.module:name`); the file's content never adds to it. Raises ValueError for a "model"
    that is not registered (naming it, the registered variants and how to opt in).
    """
    import orbax.checkpoint as ocp

    directory = os.path.abspath(resolve(directory))
    meta = read_meta(directory)
    state_dir = os.path.join(directory, STATE)
    if not os.path.isdir(state_dir):
        raise FileNotFoundError(f"{state_dir} is missing: the checkpoint at {directory!r} is incomplete; retrain it")
    name, config = meta.get("model"), meta.get("config")
    if not isinstance(name, str) or not isinstance(config, dict):
        raise ValueError(
            f'checkpoint at {directory!r}: {META} needs "model" (a variant name) and "config" (a dict '
            f"of its Config fields); got {name!r} and a {type(config).__name__}"
        )
    reserved = sorted({"seed", "allow_modules"} & set(config))  # make()'s own keywords: a file must not set them
    if reserved:
        raise ValueError(
            f'checkpoint at {directory!r}: {META}\'s "config" holds {reserved}, which are not Config '
            "fields; retrain it or remove them"
        )
    try:
        model = verifiers.make(name, allow_modules=allow_modules, **config)
    except ValueError as e:
        raise ValueError(f"checkpoint at {directory!r} ({META}): {e}") from None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, nnx.state(model))
    nnx.update(model, ocp.StandardCheckpointer().restore(state_dir, abstract))
    return model, meta
