"""Fused co-training objective (paper Sec. 3.3, Algorithm E.1, appendix B).

    L_total = L_FM + L_CT + L_decoupled + L_reg                                     (Eq. 5)
OT flow matching path X_t = t X_1 + (1 - t) X_0, X_0 ~ N(0, I) noise, X_1 data.
Batch split: the first round(B * r_ct) samples are the consistency (CT) part, the rest plain FM.
    L_FM  = |v(X_t, t) - (X_1 - X_0)|^2                                             (Eq. 6)
CT part (ours, following ManiFlow): t in {0, 0.1, ..., 0.9}, dt ~ U(0, 1), t' = min(t + dt, 1),
the same X_0 for X_t and X_t'; the EMA teacher gives
    v_target = (X_t' + (1 - t') v_ema(X_t', t') - X_t) / (1 - t)                   (Eq. 7)
    L_CT = |v(X_t, t) - v_target|^2
    L_decoupled = lambda_dec (L_CT_inv + L_inv_cross + L_var_flow)                  (Eqs. 8-10)
        L_CT_inv    = |v_inv(X_t, t) - v_inv_ema(X_t, t)|^2
        L_inv_cross = |v_inv(X_t, t) - v_inv_ema(X_t', t')|^2
        L_var_flow  = |v_var(X_t, t) - v_var_ema(X_t, t)|^2
    L_reg (appendix B, Eqs. B1-B4), L1 on v_inv of the CT part:
        lambda_temporal |v_inv - v_inv_ema(X_t', t')|                   (across flow time)
      + lambda_temporal |d_tau v_inv - d_tau v_inv_ema(X_t', t')|       (change rate along tau)
      + lambda_spatial  |v_inv - mean_batch(v_inv)|                     (batch mean held fixed: ours)
The terms against the teacher at t' (L_inv_cross, L_temp_diff, L_change_rate) are averaged over the CT
samples with t' < 1 (``train.cross_at_end = "skip"``, ours): at t' = 1 the flow's velocity is
E[X_1 - X_0 | X_1] = X_1, which would pull the one-step jump (t = 0, dt = 1, where NFE 1 samples)
toward X_1 instead of X_1 - X_0; ``"keep"`` averages over all of them.
The terms against the teacher at a later flow time (L_inv_cross, L_temp_diff, L_change_rate) use t' by
default; with ``train.cross_step = s > 0`` (ours) they use one step t + s instead ("consecutive
diffusion steps"), from a third teacher evaluation at X_{t+s} (the same X_0 and X_1).
The model is conditioned on dt as its event variable: FM samples get dt = 0, CT samples their dt.
The EMA teacher (in v_target, L_decoupled and L_reg) sees dt = 0 by default (``train.teacher_dt =
"zero"``: the instantaneous flow field, as the paper writes v_ema(X_t', t') without dt); with
``train.teacher_dt = "same"`` it sees the student's dt. Every |.|^2 and |.| is a mean over elements.
Training-time RTC (``model.rtc_max_delay`` = K > 0, arXiv 2512.05964): each sample's first d ~ U{0..K}
steps hold the true actions at flow time 1 in every point the student and the teacher see, marked by
the prefix mask, and every term is a mean over the other steps only; at K = 0 the loss is the one above.
``train.rtc_prefix_noise`` = s > 0 shows the prefix as X_1 + s N(0, I) (ours), the targets unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.profiler import record_function

from .config import TrainConfig
from .fast import repeat_tokens
from .model import KoopmanFlowNet


def split_batch(B: int, r_ct: float) -> int:
    """Size of the consistency part: round(B * r_ct), the first samples of the (shuffled) batch."""
    return int(round(B * r_ct))


def sample_fm_t(n: int, dist: str, gen: torch.Generator | None = None, device="cpu") -> torch.Tensor:
    if dist == "uniform":
        return torch.rand(n, generator=gen, device=device)
    # ManiFlow: t ~ Beta(1, 1.5) scaled by 0.999; via inverse CDF, 1 - (1 - u)^(1/1.5)
    u = torch.rand(n, generator=gen, device=device)
    return 0.999 * (1.0 - (1.0 - u) ** (1.0 / 1.5))


def sample_ct_times(n: int, gen: torch.Generator | None = None, device="cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """t in {0, 0.1, ..., 0.9}, dt ~ U(0, 1), t' = min(t + dt, 1). Returns (t, dt, t')."""
    t = torch.randint(0, 10, (n,), generator=gen, device=device).float() / 10.0
    dt = torch.rand(n, generator=gen, device=device)
    return t, dt, torch.clamp(t + dt, max=1.0)


def interpolate(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """X_t = t X_1 + (1 - t) X_0 (OT path)."""
    tt = t.view(-1, *([1] * (x1.dim() - 1)))
    return tt * x1 + (1 - tt) * x0


def ct_target(x_t: torch.Tensor, t: torch.Tensor, x_t2: torch.Tensor, t2: torch.Tensor, v_ema_t2: torch.Tensor) -> torch.Tensor:
    """Eq. 7: v_target = (X_t' + (1 - t') v_ema(X_t', t') - X_t) / (1 - t); t < 1 always."""
    s = lambda a: a.view(-1, *([1] * (x_t.dim() - 1)))  # noqa: E731
    return (x_t2 + s(1 - t2) * v_ema_t2 - x_t) / s(1 - t)


def masked_mean(x: torch.Tensor, keep: torch.Tensor | None, w: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the elements of the samples where keep (B,) is true (all when keep is None; 0 when none).
    ``w`` (B, T, 1): per-step weights within each sample (training-time RTC: 0 on the prefix)."""
    if w is None:
        per = x.flatten(1).mean(dim=1) if keep is not None else None
        if keep is None:
            return x.mean()
    else:
        ww = w.expand_as(x)
        per = (x * ww).flatten(1).sum(dim=1) / ww.flatten(1).sum(dim=1).clamp(min=1)
        if keep is None:
            return (x * ww).sum() / ww.sum().clamp(min=1)
    return (per * keep).sum() / keep.sum().clamp(min=1)


def mse(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error; with step weights ``w`` (B, T, 1) the weighted mean over the weighted elements."""
    return F.mse_loss(a, b) if w is None else masked_mean((a - b) ** 2, None, w)


def reg_loss(v_inv: torch.Tensor, v_inv_next: torch.Tensor, lambda_temporal: float, lambda_spatial: float,
             keep: torch.Tensor | None = None, w: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Appendix B: the three L1 terms on v_inv (B, T, A) against the teacher's v_inv at t + dt.
    keep (B,): the samples the two temporal terms are averaged over (see ``cross_at_end``); w (B, T, 1):
    step weights (0 on an RTC prefix; a change between steps counts where both steps do)."""
    if w is None:
        mu = v_inv.mean(dim=0, keepdim=True).detach()
        spatial = F.l1_loss(v_inv, mu.expand_as(v_inv))
        w_rate = None
    else:
        mu = ((v_inv * w).sum(dim=0, keepdim=True) / w.sum(dim=0, keepdim=True).clamp(min=1)).detach()
        spatial = masked_mean((v_inv - mu).abs(), None, w)
        w_rate = w[:, 1:] * w[:, :-1]
    return {
        "temp_diff": lambda_temporal * masked_mean((v_inv - v_inv_next).abs(), keep, w),
        "change_rate": lambda_temporal * masked_mean((v_inv.diff(dim=1) - v_inv_next.diff(dim=1)).abs(), keep, w_rate),
        "spatial": lambda_spatial * spatial,
    }


def rtc_prefix(B: int, T: int, K: int, gen: torch.Generator | None = None, device="cpu") -> torch.Tensor:
    """Training-time RTC: a delay d ~ U{0..K} per sample; returns the prefix mask (B, T), true at steps < d."""
    d = torch.randint(0, K + 1, (B,), generator=gen, device=device)
    return torch.arange(T, device=device).unsqueeze(0) < d.unsqueeze(1)


def _take(obs: dict[str, torch.Tensor], sl: slice) -> dict[str, torch.Tensor]:
    return {k: v[sl] for k, v in obs.items()}


def _split(out, n: int, k: int) -> list:
    """Split a VelocityOut of k stacked batches of n samples into its k parts."""
    def part(sl):
        return type(out)(*(None if f is None or f.dim() == 0 else f[sl] for f in
                           (out.v, out.v_inv, out.v_var, out.recon)))
    return [part(slice(i * n, (i + 1) * n)) for i in range(k)]


def fused_loss(model: KoopmanFlowNet, teacher: KoopmanFlowNet, obs: dict[str, torch.Tensor], x1: torch.Tensor,
               cfg: TrainConfig, gen: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """One step's total loss and its parts. obs and x1 normalised; x1 (B, T, A).
    With ``cfg.shortcuts`` the teacher's two evaluations (at X_t' and at X_t) run as one batched call."""
    B, dev = x1.shape[0], x1.device
    # without L_CT (the ablation train.use_ct=false) the whole batch trains as FM: the CT slice's other
    # terms (L_decoupled, L_reg) are defined on its (t, t + dt) pairs and go with it
    n_ct = split_batch(B, cfg.r_ct) if cfg.use_ct else 0
    x0 = torch.randn(x1.shape, generator=gen, device=dev)

    # FM part: t from the configured distribution, dt = 0
    t_fm = sample_fm_t(B - n_ct, cfg.fm_t_dist, gen, dev)
    # CT part
    t_ct, dt_ct, t2_ct = sample_ct_times(n_ct, gen, dev)
    t = torch.cat([t_ct, t_fm])
    dt = torch.cat([dt_ct, torch.zeros_like(t_fm)])
    x_t = interpolate(x0, x1, t)
    # training-time RTC (model.rtc_max_delay = K > 0): the first d ~ U{0..K} steps of every sample are the
    # committed prefix, given at flow time 1 (X_t = X_1 there) and marked for the model, with no loss on them
    # (train.rtc_prefix_noise: the prefix shown is X_1 plus Gaussian noise, as a chunk planned earlier is)
    pm = w = pm_c = w_c = shown = None
    if model.cfg.rtc_max_delay > 0:
        pm = rtc_prefix(B, x1.shape[1], model.cfg.rtc_max_delay, gen, dev)
        w = (~pm).to(x1.dtype).unsqueeze(-1)
        pm_c, w_c = pm[:n_ct], w[:n_ct]
        shown = x1
        if cfg.rtc_prefix_noise > 0:
            shown = x1 + cfg.rtc_prefix_noise * torch.randn(x1.shape, generator=gen, device=dev)
        x_t = torch.where(pm.unsqueeze(-1), shown, x_t)

    def at_prefix(x: torch.Tensor) -> torch.Tensor:  # a CT-part point with the prefix held as shown
        return x if pm_c is None else torch.where(pm_c.unsqueeze(-1), shown[:n_ct], x)

    want_recon = model.cfg.koopman_recon and model.has_hkffn
    with record_function("kf/encoders"):
        c, tok = model.encode_obs(obs)
    with record_function("kf/student_velocity"):
        out = model.velocity(x_t, t, dt, c, tok, want_recon=want_recon, prefix_mask=pm)
    parts: dict[str, torch.Tensor] = {}
    parts["fm"] = mse(out.v[n_ct:], (x1 - x0)[n_ct:], None if w is None else w[n_ct:])

    if n_ct > 0:
        xt_c, x1_c, x0_c = x_t[:n_ct], x1[:n_ct], x0[:n_ct]
        x_t2 = at_prefix(interpolate(x0_c, x1_c, t2_ct))
        with torch.no_grad(), record_function("kf/teacher"):
            tc, ttok = teacher.encode_obs(_take(obs, slice(0, n_ct)))
            dt_te = dt_ct if cfg.teacher_dt == "same" else torch.zeros_like(dt_ct)
            dt_an = dt_ct if cfg.anchor_dt == "same" else torch.zeros_like(dt_ct)  # at the student's own point
            # the teacher's points: (X_t', t') for the CT target and, as needed, (X_t, t) for the anchor terms
            # and (X_{t+s}, t+s) for the cross terms when they are one step s later (train.cross_step)
            points = {"t2": (x_t2, t2_ct, dt_te)}
            if model.has_hkffn and cfg.use_decoupled and {"ct_inv", "var_flow"} & set(cfg.dec_terms):
                points["anchor"] = (xt_c, t_ct, dt_an)
            cross_used = model.has_hkffn and (cfg.use_reg or (cfg.use_decoupled and "inv_cross" in cfg.dec_terms))
            if cross_used and cfg.cross_step > 0:
                t3_ct = torch.clamp(t_ct + cfg.cross_step, max=1.0)
                dt_cr = torch.full_like(dt_ct, cfg.cross_step) if cfg.teacher_dt == "same" else torch.zeros_like(dt_ct)
                points["cross"] = (at_prefix(interpolate(x0_c, x1_c, t3_ct)), t3_ct, dt_cr)
            if cfg.shortcuts and len(points) > 1:  # all of them as one batched call
                k = len(points)
                xs, ts, ds = (torch.cat(z) for z in zip(*points.values()))
                te = dict(zip(points, _split(teacher.velocity(xs, ts, ds, torch.cat([tc] * k), repeat_tokens(ttok, k),
                                                              prefix_mask=None if pm_c is None else torch.cat([pm_c] * k)),
                                             n_ct, k)))
            else:
                te = {name: teacher.velocity(x, t_, d, tc, ttok, prefix_mask=pm_c) for name, (x, t_, d) in points.items()}
            te2, te1 = te["t2"], te.get("anchor")
            te3, t_cross = (te["cross"], points["cross"][1]) if "cross" in te else (te2, t2_ct)
            target = ct_target(xt_c, t_ct, x_t2, t2_ct, te2.v)
        parts["ct"] = mse(out.v[:n_ct], target, w_c)
        if model.has_hkffn:
            v_inv, v_var = out.v_inv[:n_ct], out.v_var[:n_ct]
            # the terms against the teacher's raw velocity at t': at t' = 1 it is E[X_1 - X_0 | X_1] = X_1,
            # not X_1 - X_0 (X_1 holds no trace of X_0), so there they are left out (cross_at_end="skip")
            keep = (t_cross < 1.0).float() if cfg.cross_at_end == "skip" else None
            if cfg.use_decoupled:
                terms = {"ct_inv": lambda: mse(v_inv, te1.v_inv, w_c),
                         "inv_cross": lambda: masked_mean((v_inv - te3.v_inv) ** 2, keep, w_c),
                         "var_flow": lambda: mse(v_var, te1.v_var, w_c)}
                for name in cfg.dec_terms:
                    parts[name] = cfg.lambda_dec * terms[name]()
            if cfg.use_reg:
                parts.update(reg_loss(v_inv, te3.v_inv, cfg.lambda_temporal, cfg.lambda_spatial, keep, w_c))
    if want_recon and out.recon is not None:
        parts["recon"] = cfg.lambda_recon * out.recon
    total = sum(parts.values())
    return total, {k: float(v.detach()) for k, v in parts.items()}
