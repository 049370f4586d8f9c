"""Bound the CUDA graphs that MJX-Warp's FFI calls keep on a GPU.

Each MJX-Warp kernel group runs as a Warp ``jax_callable`` that captures one CUDA graph per set of
buffer addresses it is called with and keeps up to 32 of them (Warp's default). A captured graph
owns the scratch memory its kernels allocated inside the capture (the convex narrowphase's
per-call buffers, 1.7 GB at 8192 worlds of a LIBERO scene). A host loop whose buffers move
between calls (JAX gives a jitted step fresh outputs each call) therefore accumulates up to 32
copies of that scratch and runs out of memory on an 80 GB card at a few thousand worlds.

Two remedies, used together by the batched loops here: donate the state into the jitted step
(its outputs reuse the inputs' buffers, so addresses repeat and the first graph is replayed),
and :func:`cap` the cache of every callable registered so far. On the CPU nothing is captured
and both are no-ops.
"""

from __future__ import annotations

DEFAULT_CAP = 2


def cap(n: int = DEFAULT_CAP) -> int:
    """Keep at most ``n`` captured graphs per MJX-Warp FFI callable traced so far (call it after
    the first call of a jitted step has traced it). Returns how many callables it bounded: 0
    when this MuJoCo build keeps no such registry (then there is nothing to bound)."""
    if n < 1:
        raise ValueError(f"the graph cache needs room for one graph at least, got {n}")
    try:
        from mujoco.mjx.warp import ffi
    except ImportError:
        return 0
    registry = getattr(ffi, "_JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY", None)
    if registry is None:
        return 0
    for callable_ in list(registry.values()):
        callable_.graph_cache_max = n
    return len(registry)
