"""Worked example of a verifier variant (docs/verifiers.md): a temporal convolution over the window.

    InputEncoder -> causal Conv1D over the last `window` samples (96 -> hidden) -> ReLU
        -> Linear(hidden) -> ReLU -> the shared heads

Same interface as `corrector.verifier.Verifier`. Before the first sample the sequence is padded
with copies of it (as `train.dataset` pads windows at an episode's start), so the online step keeps
the last window - 1 encoded samples in a buffer that `init_carry` fills with the first one.
Single frame (`temporal=False`) keeps only the current sample's tap of the kernel.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from corrector import verifiers
from corrector.verifier import Heads, InputEncoder, Inputs, VerifierConfig, probabilities


@dataclasses.dataclass(frozen=True)
class TCNConfig(VerifierConfig):
    pass  # the kernel spans `window` samples; `hidden` output channels


@verifiers.register("tcn")
class TCNVerifier(nnx.Module):
    """Carry: (B, window - 1, visual_dim + sa_dim) the last encoded samples, oldest first."""

    Config = TCNConfig

    def __init__(self, cfg: TCNConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.encoder = InputEncoder(cfg, rngs=rngs)
        width = cfg.visual_dim + cfg.sa_dim
        self.kernel = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (cfg.window, width, cfg.hidden)))
        self.bias = nnx.Param(jnp.zeros(cfg.hidden))
        self.mix = nnx.Linear(cfg.hidden, cfg.hidden, rngs=rngs)
        self.heads = Heads(cfg.hidden, rngs=rngs)
        # Single frame: only the last (current-sample) tap of the kernel is used.
        self.taps = tuple(
            1.0 if (self.encoder.mask.temporal or k == cfg.window - 1) else 0.0 for k in range(cfg.window)
        )

    def _features(self, e_padded):
        """(B, T + window - 1, width) -> (B, T, hidden)."""
        kernel = self.kernel[...] * jnp.asarray(self.taps)[:, None, None]
        y = jax.lax.conv_general_dilated(e_padded, kernel, (1,), "VALID", dimension_numbers=("NWC", "WIO", "NWC"))
        return jax.nn.relu(self.mix(jax.nn.relu(y + self.bias[...])))

    def __call__(self, x: Inputs):
        e = self.encoder(x)  # (B, T, width)
        pad = jnp.repeat(e[:, :1], self.cfg.window - 1, axis=1)
        return self.heads(self._features(jnp.concatenate([pad, e], axis=1)))

    def init_carry(self, x0: Inputs) -> jax.Array:
        """(B, window - 1, width): the first sample's encoding, repeated."""
        return jnp.repeat(self.encoder(x0)[:, None], self.cfg.window - 1, axis=1)

    def step(self, carry, x_t: Inputs):
        window = jnp.concatenate([carry, self.encoder(x_t)[:, None]], axis=1)
        h = self._features(window)[:, 0]
        return (window[:, 1:], *probabilities(*self.heads(h)))
