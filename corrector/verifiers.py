"""Verifier variants by name, so `python -m train.verifier --model NAME` and checkpoints pick one.

    @verifiers.register("my_model")
    class MyVerifier(nnx.Module):
        Config = MyConfig            # frozen dataclass with at least `mask` and `window`
        def __init__(self, cfg, *, rngs): ...
        def __call__(self, x): ...                 # Inputs (B, T, ...) -> (B, T), (B, T, 5) logits
        def init_carry(self, x0): ...              # Inputs (B, ...) -> carry
        def step(self, carry, x_t): ...            # -> carry, risk prob (B,), stage probs (B, 5)

    verifiers.names()                      # ["gru", "tcn", ...]
    model = verifiers.make("gru", seed=0, mask="vision_only")

Builtins: `gru` (corrector.verifier, the paper's) and `tcn` (corrector.tcn, the worked example of
docs/verifiers.md). A variant outside these modules is named `package.module:name`; `make` imports
the module (which registers it) first. See docs/verifiers.md for the contract.
"""

from __future__ import annotations

import dataclasses
import importlib

_REGISTRY: dict[str, type] = {}
_BUILTINS = ("corrector.verifier", "corrector.tcn")


def register(name: str):
    """Class decorator: `@register("gru")`. A name can be registered by one class only."""

    def add(cls):
        old = _REGISTRY.get(name)
        if old is not None and old.__qualname__ != cls.__qualname__:
            raise ValueError(f"verifier name {name!r} is taken by {old.__module__}.{old.__qualname__}; pick another name")
        for attr in ("Config", "__call__", "init_carry", "step"):
            if not hasattr(cls, attr):
                raise TypeError(f"verifier {name!r} ({cls.__qualname__}) has no `{attr}`; see docs/verifiers.md")
        _REGISTRY[name] = cls
        return cls

    return add


def _load_builtins() -> None:
    for m in _BUILTINS:
        importlib.import_module(m)


def names() -> list[str]:
    _load_builtins()
    return sorted(_REGISTRY)


def get(name: str) -> type:
    """The class registered as `name` (or `package.module:name`, importing the module)."""
    _load_builtins()
    if name not in _REGISTRY and ":" in name:
        module, short = name.split(":", 1)
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise ValueError(f"verifier {name!r}: cannot import module {module!r} ({e})") from e
        if short in _REGISTRY:
            return _REGISTRY[short]
    if name not in _REGISTRY:
        raise ValueError(f"unknown verifier {name!r}; registered: {sorted(_REGISTRY)} "
                         "(a variant in your own module: --model package.module:name)")
    return _REGISTRY[name]


def make(name: str, *, seed: int = 0, **config):
    """A fresh model of variant `name`; `config` overrides fields of its `Config`."""
    from flax import nnx

    cls = get(name)
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(config) - fields)
    if unknown:
        raise ValueError(f"verifier {name!r} has no config field(s) {unknown}; its fields: {sorted(fields)}")
    return cls(cls.Config(**config), rngs=nnx.Rngs(seed))
