"""A learned BTF decoder in the manner of neural BTFs (Rainer et al. 2019), for comparison with the
store's Phong + residual PCA (``bench/bench_neural_btf.py``; not used by the pipeline or the renderer).

Each texel of each patch has a latent code z (``latent_dim`` values); one small MLP per object maps
(z, l, v, h) → RGB, with l, v the local light and view directions of the sample (``samples/dirs``, unit
vectors in the patch frame, n = +z) and h = unit(l + v). Codes and network are optimised together on the
observed texels (an auto-decoder: Rainer et al. obtain the codes from an encoder over each texel's
samples; with one object and no new texels to encode, optimising the codes directly is the same model at
decode time). Values are learned in 8-bit units / 255.

PyTorch is imported only inside the functions (the optional extra ``lightdome[neural]``): nothing else in
the package needs it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from lightdome.core.reflectance import unit_from_local

N_DIR_FEATURES = 9  # l, v, h (3 each)


@dataclass(frozen=True)
class DecoderConfig:
    latent_dim: int = 4
    hidden: int = 64
    layers: int = 2  # hidden layers
    steps: int = 3000
    batch: int = 4096
    lr: float = 5e-3
    seed: int = 0
    threads: int = 1  # 2 threads on a shared 2-core machine were 40× slower


@dataclass
class NeuralBTF:
    """A trained decoder: ``latents`` (P, T, d) float32, the network's weights as float32 arrays."""

    config: DecoderConfig
    latents: np.ndarray
    weights: list[tuple[np.ndarray, np.ndarray]]  # (W (out, in), b (out,)) per linear layer
    losses: list[float] = field(default_factory=list)  # training MSE (in (8-bit/255)²), every 100 steps
    seconds: float = 0.0

    def n_values(self) -> int:
        return int(self.latents.size + sum(w.size + b.size for w, b in self.weights))

    def nbytes(self, bytes_per_value: int = 2) -> int:
        return self.n_values() * bytes_per_value

    def rounded(self, dtype=np.float16) -> NeuralBTF:
        """The same decoder with every value rounded to ``dtype`` (how it would be stored)."""
        r = lambda a: a.astype(dtype).astype(np.float32)  # noqa: E731
        return NeuralBTF(self.config, r(self.latents), [(r(w), r(b)) for w, b in self.weights],
                         self.losses, self.seconds)

    def predict(self, patches: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """RGB (N, Q, T, 3) in 8-bit units (not clipped) of patches ``patches`` (N,) at their local directions
        ``dirs`` (N, Q, 4) (θl, φl, θv, φv in degrees). Plain numpy."""
        z = self.latents[np.asarray(patches)]  # (N, T, d)
        f = direction_features(dirs)  # (N, Q, 9)
        N, Q = f.shape[:2]
        T, d = z.shape[1:]
        x = np.concatenate([np.broadcast_to(z[:, None], (N, Q, T, d)),
                            np.broadcast_to(f[:, :, None], (N, Q, T, f.shape[-1]))], -1)
        for i, (w, b) in enumerate(self.weights):
            x = x @ w.T + b
            if i < len(self.weights) - 1:
                x = np.maximum(x, 0.0)
        return x * 255.0


def network_values(latent_dim: int, hidden: int, layers: int) -> int:
    """Number of weights and biases of the MLP (latent_dim + 9 → hidden ×layers → 3)."""
    sizes = [latent_dim + N_DIR_FEATURES] + [hidden] * layers + [3]
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


def direction_features(dirs: np.ndarray) -> np.ndarray:
    """(…, 4) local (θl, φl, θv, φv) in degrees → (…, 9) l, v and h = unit(l + v)."""
    dirs = np.asarray(dirs, np.float64)
    lv = unit_from_local(dirs[..., 0], dirs[..., 1])
    vv = unit_from_local(dirs[..., 2], dirs[..., 3])
    h = lv + vv
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-9)
    return np.concatenate([lv, vv, h], -1).astype(np.float32)


def train_decoder(Y: np.ndarray, W: np.ndarray, dirs: np.ndarray, config: DecoderConfig = DecoderConfig(),
                  log=None) -> NeuralBTF:
    """Latent codes and decoder fitted to the observations ``Y`` (P, M, T, 3) (8-bit units) where ``W``
    (P, M, T) is true, at directions ``dirs`` (P, M, 4). Adam on random mini-batches of observed texels,
    cosine-decayed learning rate."""
    import torch

    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    P, M, T, C = Y.shape
    p_idx, m_idx, t_idx = np.nonzero(W)
    if p_idx.size == 0:
        raise ValueError("no observed texels to train on")
    target = torch.from_numpy((Y[p_idx, m_idx, t_idx] / 255.0).astype(np.float32))
    code_idx = torch.from_numpy(p_idx * T + t_idx)
    dir_idx = torch.from_numpy(p_idx * M + m_idx)
    feats = torch.from_numpy(direction_features(dirs).reshape(P * M, N_DIR_FEATURES))
    latents = torch.nn.Parameter(0.1 * torch.randn(P * T, config.latent_dim))
    mods: list = []
    width = config.latent_dim + N_DIR_FEATURES
    for _ in range(config.layers):
        mods += [torch.nn.Linear(width, config.hidden), torch.nn.ReLU()]
        width = config.hidden
    mods.append(torch.nn.Linear(width, C))
    net = torch.nn.Sequential(*mods)
    opt = torch.optim.Adam([{"params": [latents]}, {"params": net.parameters()}], lr=config.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / max(config.steps, 1), 1.0))))
    n = p_idx.size
    losses = []
    t0 = time.perf_counter()
    for step in range(config.steps):
        b = torch.from_numpy(rng.integers(0, n, min(config.batch, n)))
        x = torch.cat([latents[code_idx[b]], feats[dir_idx[b]]], 1)
        loss = torch.mean((net(x) - target[b]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == config.steps - 1:
            losses.append(float(loss.detach()))
            if log is not None and step % 1000 == 0:
                log(f"  step {step}: mse {losses[-1] * 255 ** 2:.1f} (8-bit²)")
    weights = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy())
               for m in net if isinstance(m, torch.nn.Linear)]
    return NeuralBTF(config, latents.detach().numpy().reshape(P, T, config.latent_dim).copy(), weights,
                     losses, time.perf_counter() - t0)
