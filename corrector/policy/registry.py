"""Embedded policies by name: what `python -m corrector.policy.server --policy NAME` and the benchmarks
can build in-process.

    @register("noop")
    class NoopPolicy: ...

    policy = make("noop", horizon=10)
    policy = from_spec("scripted:notice_prob=0.6,check_grasp=true")   # a command line's --policy
    policy = from_spec("bc:runs/policy_object")    # a factory with `positional = "path"` takes it bare

A spec selects a registered name and never imports a module: a policy in your own code is available
once your code (which calls `register`) is imported.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable

from corrector.policy import Policy

# Modules whose import registers the policies that ship with the package.
_BUILTIN_MODULES = ("corrector.policy.noop", "corrector.policy.scripted", "corrector.policy.bc")

_FACTORIES: dict[str, Callable[..., Policy]] = {}


def register(name: str) -> Callable[[Callable[..., Policy]], Callable[..., Policy]]:
    """Decorator: register `factory(**kwargs) -> Policy` (a class or a function) under `name`."""

    def decorate(factory: Callable[..., Policy]) -> Callable[..., Policy]:
        known = _FACTORIES.get(name)
        if known is not None and known is not factory:
            raise ValueError(f"policy {name!r} is already registered by {known.__module__}.{known.__qualname__}")
        _FACTORIES[name] = factory
        return factory

    return decorate


def names() -> list[str]:
    """Registered policy names, sorted."""
    _load_builtins()
    return sorted(_FACTORIES)


def make(name: str, **kwargs) -> Policy:
    """Build the policy registered as `name` with the factory's keyword arguments."""
    _load_builtins()
    if name not in _FACTORIES:
        raise ValueError(f"unknown policy {name!r}; registered: {', '.join(sorted(_FACTORIES))}")
    factory = _FACTORIES[name]
    try:
        accepted = inspect.signature(factory).parameters
    except (TypeError, ValueError):  # a builtin without a signature: let the call say
        accepted = None
    if accepted is not None and not any(p.kind is p.VAR_KEYWORD for p in accepted.values()):
        unknown = sorted(set(kwargs) - set(accepted))
        if unknown:
            raise ValueError(
                f"policy {name!r} takes no argument {', '.join(map(repr, unknown))}; its arguments: "
                f"{', '.join(accepted) or '(none)'}"
            )
    return factory(**kwargs)


def _load_builtins() -> None:
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def parse_arg(item: str) -> tuple[str, int | float | bool | str]:
    """ "horizon=10" -> ("horizon", 10); values become int, float or bool where they parse as one."""
    key, sep, text = item.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"a policy argument takes key=value, got {item!r}")
    key, text = key.strip(), text.strip()
    if text.lower() in ("true", "false"):
        return key, text.lower() == "true"
    for kind in (int, float):
        try:
            return key, kind(text)
        except ValueError:
            pass
    return key, text


def parse_spec(spec: str) -> tuple[str, dict]:
    """ "scripted:notice_prob=0.6,retry=true" -> ("scripted", {"notice_prob": 0.6, "retry": True}).

    A factory that declares `positional = "path"` also takes its first argument bare, as text:
    "bc:runs/policy_object,replan=5" -> ("bc", {"path": "runs/policy_object", "replan": 5}) (such a
    value cannot hold "," or "=")."""
    name, _, args = spec.partition(":")
    items = [a for a in args.split(",") if a.strip()]
    kwargs = {}
    positional = _positional(name)
    if positional and items and "=" not in items[0]:
        kwargs[positional] = items.pop(0).strip()
    named = dict(parse_arg(a) for a in items)
    if set(kwargs) & set(named):
        raise ValueError(f"policy {name!r} got {positional!r} both bare and as {positional}=... in {spec!r}")
    return name, {**kwargs, **named}


def _positional(name: str) -> str | None:
    """The keyword a registered factory takes bare in a spec (its `positional` attribute), if any."""
    _load_builtins()
    return getattr(_FACTORIES.get(name), "positional", None)


def from_spec(spec: str) -> Policy:
    """A command line's `--policy`: "ws://host:port", or a registered name with optional factory
    arguments after a colon ("scripted", "scripted:notice_prob=0.6,horizon=8", "noop")."""
    if spec.startswith("ws://"):
        from corrector.policy.client import WebsocketPolicy

        return WebsocketPolicy.from_uri(spec)
    name, kwargs = parse_spec(spec)
    return make(name, **kwargs)
