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
    model = verifiers.make("mypkg.verifiers:lstm", allow_modules=("mypkg.verifiers",))

Builtins: `gru` (corrector.verifier, the paper's) and `tcn` (corrector.tcn, the worked example of
docs/verifiers.md). A variant outside these modules is named `package.module:name`.

Importing a module runs its code, and a name can come from a file (a checkpoint's verifier.json), so
a lookup never imports a module on its own: `package.module:name` resolves when that module is
already imported (the builtins, or code the caller imported) or when the caller lists it in
`allow_modules` (a command line's `--allow-module package.module`). Nothing read from a file may
add to `allow_modules`.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
from collections.abc import Iterable

_REGISTRY: dict[str, type] = {}
_BUILTINS = ("corrector.verifier", "corrector.tcn")


def register(name: str):
    """Class decorator: `@register("gru")`. A name can be registered by one class only."""

    def add(cls):
        old = _REGISTRY.get(name)
        if old is not None and old.__qualname__ != cls.__qualname__:
            raise ValueError(
                f"verifier name {name!r} is taken by {old.__module__}.{old.__qualname__}; pick another name"
            )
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


def get(name: str, *, allow_modules: Iterable[str] = ()) -> type:
    """The class registered as `name`, or as `package.module:name`.

    `package.module:name` imports `package.module` only if it is in `allow_modules` (exact module
    names, from the caller, never from a file); an already-imported module needs no permission.
    Raises ValueError naming the variant, the registered ones and how to opt in.
    """
    if isinstance(allow_modules, str):  # a bare str would be read as its characters
        raise TypeError(
            f"allow_modules takes a sequence of module names, got the str {allow_modules!r}; "
            f"write allow_modules=({allow_modules!r},)"
        )
    _load_builtins()
    module, sep, short = name.partition(":")
    if not sep:
        if name not in _REGISTRY:
            raise ValueError(
                f"unknown verifier {name!r}; registered: {sorted(_REGISTRY)} (a variant in your own "
                "module: name it package.module:NAME and allow that module, allow_modules="
                "('package.module',), on a command line --allow-module package.module)"
            )
        return _REGISTRY[name]
    if module not in sys.modules:
        if module not in set(allow_modules):
            raise ValueError(
                f"verifier {name!r} is not registered: its module {module!r} is not imported, and importing it would "
                f"run its code; registered: {sorted(_REGISTRY)}. If you trust {module!r}, allow it explicitly: "
                f"allow_modules=({module!r},), on a command line --allow-module {module}"
            )
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise ValueError(f"verifier {name!r}: cannot import module {module!r} ({e})") from e
    if short not in _REGISTRY:
        raise ValueError(
            f"verifier {name!r}: module {module!r} registers no variant {short!r}; registered: {sorted(_REGISTRY)}"
        )
    return _REGISTRY[short]


def make(name: str, *, seed: int = 0, allow_modules: Iterable[str] = (), **config):
    """A fresh model of variant `name` (see `get` for `allow_modules`); `config` overrides fields of
    its `Config`."""
    from flax import nnx

    cls = get(name, allow_modules=allow_modules)
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(config) - fields)
    if unknown:
        raise ValueError(f"verifier {name!r} has no config field(s) {unknown}; its fields: {sorted(fields)}")
    return cls(cls.Config(**config), rngs=nnx.Rngs(seed))
