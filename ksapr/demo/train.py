"""Train the demo's small APR (``ksapr-tiny``) on CPU, seeded, time-bounded, with a progress bar."""

from __future__ import annotations

import time

import cv2
import numpy as np
from tqdm import tqdm


def load_images(paths, size=(96, 128)) -> np.ndarray:
    """Files → float32 ``[N, 3, H, W]`` RGB in [0, 1], with the runtime's own preprocessing rule."""
    from ksapr.runtime.apr import PreprocessRule

    rule = PreprocessRule("resize", size)
    return np.concatenate([rule.apply(cv2.imread(str(p), cv2.IMREAD_COLOR)) for p in paths])


def train_apr(
    images: np.ndarray,
    t: np.ndarray,
    q: np.ndarray,
    seconds: float = 100.0,
    max_epochs: int = 200,
    seed: int = 0,
    beta: float = 2.0,
    progress: bool = True,
):
    """AdamW on L1(position) + β·L1(unit quaternion), light colour jitter, cosine learning rate over
    exactly ``max_epochs`` (seeded, so a run is repeatable on any machine).  ``seconds`` is a safety
    cap: hitting it fails the run loudly (:class:`~ksapr.errors.KsaprError`) instead of training fewer
    epochs silently, which would change every figure."""
    import torch

    from ksapr.export.models.tiny import TinyAPR

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    torch.set_num_threads(2)
    net = TinyAPR()
    mean, scale = t.mean(0), t.std(0) + 1e-3
    net.pos_mean.copy_(torch.tensor(mean, dtype=torch.float32))
    net.pos_scale.copy_(torch.tensor(scale, dtype=torch.float32))
    qs = np.where(q[:, :1] < 0, -q, q)  # one hemisphere, like the database's quaternions
    x = torch.from_numpy(images)
    tt = torch.tensor(t, dtype=torch.float32)
    qq = torch.tensor(qs, dtype=torch.float32)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    n, bs = len(x), 32
    t0 = time.perf_counter()
    bar = tqdm(total=max_epochs, desc="training APR", unit="epoch", disable=not progress, leave=False)
    epochs, loss_v = 0, float("nan")
    base_lr = opt.param_groups[0]["lr"]
    while epochs < max_epochs and time.perf_counter() - t0 < seconds:
        net.train()
        perm = torch.from_numpy(rng.permutation(n))
        losses = []
        for i in range(0, n, bs):
            idx = perm[i : i + bs]
            xb = x[idx]
            jitter = torch.from_numpy(rng.uniform(0.85, 1.15, (len(idx), 3, 1, 1)).astype(np.float32))
            xb = (xb * jitter).clamp(0, 1)
            out = net(xb)
            qh = out[:, 3:] / out[:, 3:].norm(dim=1, keepdim=True).clamp_min(1e-8)
            loss = ((out[:, :3] - tt[idx]) / torch.tensor(scale, dtype=torch.float32)).abs().mean() + beta * (
                qh - qq[idx]
            ).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        epochs += 1
        for g in opt.param_groups:  # cosine annealing over the planned epochs
            g["lr"] = base_lr * 0.5 * (1 + np.cos(np.pi * epochs / max_epochs))
        loss_v = float(np.mean(losses))
        bar.update()
        bar.set_postfix(loss=f"{loss_v:.3f}")
    bar.close()
    if epochs < max_epochs:
        from ksapr.errors import KsaprError

        raise KsaprError(
            f"APR training hit its {seconds:.0f} s safety cap after {epochs} of {max_epochs} epochs; a shorter "
            "training would change every figure, so the demo stops here (this machine is much slower than expected)"
        )
    net.eval()
    return net, {"epochs": epochs, "seconds": time.perf_counter() - t0, "final_loss": loss_v}
