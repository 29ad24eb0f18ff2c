"""Realism of (adversarial) histories: violation rate, curve similarity, deviation.

Violation rate VR: a history violates the dynamics if NO dense bicycle trajectory with controls inside the
hard bounds passes within `tol` metres of every observed point. We test this with a bounded
dense fit (`bounded_fit`: projected Levenberg-Marquardt on the controls, no soft penalties) and call the
history a violation when its fit error stays above `tol`. Naive 2 Hz finite
differences of real annotations are too noisy for this judgement (reference notes §7), hence the tolerant
dense fit. Curvature and acceleration violations are reported separately by widening the other bound
tenfold (not removing it: with unbounded acceleration almost any point set is reachable).
The VR of the unattacked histories is the floor and must be reported next to every attack's.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import similaritymeasures
import torch
from torch import Tensor

from advdo.bounds import PhysicalBounds
from advdo.dynamics import rollout
from advdo.reconstruct import CONTROL_SCALE, STATE_SCALE, initial_guess, require_grad_mode

RELAXED = 10.0  # the other bound is widened this much when one bound is tested alone


def bounded_fit(
    hist: Tensor, mask: Tensor, dt: float, bounds: PhysicalBounds, factor: int = 5, iterations: int = 30
) -> Tensor:
    """Fit error [M] (max metres at the observed points) of the best bounded dense trajectory found.

    Projected Levenberg-Marquardt on (s0, controls) in scaled units, starting from interpolation + Phi^-1
    with the controls projected: the fit is underdetermined (2 (J - 1) + 4 unknowns, 2 H residuals), so
    the damped minimum-norm step reaches any reachable set of points in a few iterations; controls at a
    bound whose step points outward are frozen for that step. Rows are independent (batched over M).
    """
    hist, mask = hist.detach(), mask.bool()
    s0, controls = initial_guess(hist, mask, dt, factor)
    c_scale, s_scale = hist.new_tensor(CONTROL_SCALE), hist.new_tensor(STATE_SCALE)
    lo = (bounds.lower(hist) / c_scale).expand_as(controls).flatten(1)
    hi = (bounds.upper(hist) / c_scale).expand_as(controls).flatten(1)
    m, nu = len(hist), controls[0].numel()
    z = torch.cat([(bounds.project(controls) / c_scale).flatten(1), s0 / s_scale], dim=1)  # [M, P]
    lo = torch.cat([lo, torch.full_like(z[:, nu:], -torch.inf)], dim=1)
    hi = torch.cat([hi, torch.full_like(z[:, nu:], torch.inf)], dim=1)
    weight = mask[..., None].expand(-1, -1, 2).flatten(1).to(hist.dtype)  # [M, 2H]

    def residual(zz: Tensor) -> Tensor:
        u = zz[:, :nu].view_as(controls) * c_scale
        states = rollout(zz[:, nu:] * s_scale, u, dt / factor)
        return (states[:, ::factor, :2] - hist).flatten(1) * weight  # [M, 2H]

    def lm_step(jac: Tensor, r: Tensor, lam: Tensor, free: Tensor) -> Tensor:
        jf = jac * free[:, None, :]
        eye = torch.eye(jac.shape[1], dtype=jac.dtype, device=jac.device)
        a = jf @ jf.transpose(1, 2) + lam[:, None, None] * eye
        return -(jf.transpose(1, 2) @ torch.linalg.solve(a, r[..., None])).squeeze(-1)

    lam = torch.full((m,), 1e-3, dtype=hist.dtype, device=hist.device)
    with torch.no_grad():
        r = residual(z)
    cost = (r * r).sum(-1)
    for _ in range(iterations):
        with torch.enable_grad():
            jac = torch.func.jacrev(lambda zz: residual(zz).sum(0))(z).permute(1, 0, 2)  # [M, 2H, P]
        free = torch.ones_like(z)
        step = lm_step(jac, r, lam, free)
        blocked = ((z <= lo + 1e-9) & (step < 0)) | ((z >= hi - 1e-9) & (step > 0))
        step = lm_step(jac, r, lam, (~blocked).to(z.dtype))
        candidate = torch.maximum(torch.minimum(z + step, hi), lo)
        with torch.no_grad():
            r_new = residual(candidate)
        cost_new = (r_new * r_new).sum(-1)
        better = cost_new < cost
        z = torch.where(better[:, None], candidate, z)
        r = torch.where(better[:, None], r_new, r)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, lam / 3, lam * 4).clamp(1e-9, 1e6)
    dist = (r.view(m, -1, 2)).norm(dim=-1)
    return torch.where(mask, dist, torch.zeros_like(dist)).amax(-1)


def feasible(
    hist: Tensor,
    mask: Tensor,
    dt: float,
    bounds: PhysicalBounds,
    factor: int = 5,
    iterations: int = 30,
    tol: float = 0.1,
) -> tuple[Tensor, Tensor]:
    """(feasible [M] bool, fit error [M] metres) of histories [M, H, 2] under the hard bounds."""
    require_grad_mode("violation_rate")
    fit = bounded_fit(hist, mask, dt, bounds, factor, iterations)
    return fit <= tol, fit


def violation_rate(
    hist: Tensor,
    mask: Tensor,
    dt: float,
    bounds: PhysicalBounds | None = None,
    factor: int = 5,
    iterations: int = 30,
    tol: float = 0.1,
) -> dict[str, Tensor]:
    """Violations of histories [M, H, 2] (mask [M, H]); per-history bools and the rates.

    Keys: `violation`, `curvature_violation`, `acceleration_violation` ([M] bool), `fit_error` [M] (m),
    `VR`, `VR_curvature`, `VR_acceleration` (scalar shares; 0 for M = 0).
    """
    bounds = bounds or PhysicalBounds()
    kwargs = {"factor": factor, "iterations": iterations, "tol": tol}
    ok, fit = feasible(hist, mask, dt, bounds, **kwargs)
    curv_only = dataclasses.replace(
        bounds, acc_min=RELAXED * bounds.acc_min, acc_max=RELAXED * bounds.acc_max
    )
    acc_only = dataclasses.replace(bounds, curvature_max=RELAXED * bounds.curvature_max)
    ok_curv, _ = feasible(hist, mask, dt, curv_only, **kwargs)
    ok_acc, _ = feasible(hist, mask, dt, acc_only, **kwargs)
    out = {
        "violation": ~ok,
        "curvature_violation": ~ok_curv,
        "acceleration_violation": ~ok_acc,
        "fit_error": fit,
    }
    for key, name in (
        ("VR", "violation"),
        ("VR_curvature", "curvature_violation"),
        ("VR_acceleration", "acceleration_violation"),
    ):
        out[key] = out[name].float().mean() if len(hist) else hist.new_zeros(())
    return out


def history_deviation(orig: Tensor, adv: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """(mean, max) distance in metres [M] between histories [M, H, 2] at the observed steps."""
    d = (adv - orig).norm(dim=-1)
    m = mask.to(d.dtype)
    return (d * m).sum(-1) / m.sum(-1).clamp(min=1), torch.where(mask, d, torch.zeros_like(d)).amax(-1)


SIMILARITIES = ("dtw", "frechet", "pcm", "area", "curve_length")


def curve_similarity(orig: Tensor, adv: Tensor, mask: Tensor) -> dict[str, np.ndarray]:
    """Curve distances [M] between original and adversarial histories, via `similaritymeasures`.

    DTW, discrete Frechet, partial curve mapping (PCM), area between curves and curve-length measure,
    on the observed steps of each history (histories with < 2 observed steps give NaN). Per-curve numpy
    code (the package has no batched API); used for reporting, not inside the attack.
    """
    a, b, m = orig.detach().cpu().double().numpy(), adv.detach().cpu().double().numpy(), mask.cpu().numpy()
    out = {name: np.full(len(a), np.nan) for name in SIMILARITIES}
    for i in range(len(a)):
        p, q = a[i][m[i]], b[i][m[i]]
        if len(p) < 2:
            continue
        out["dtw"][i] = similaritymeasures.dtw(p, q)[0]
        out["frechet"][i] = similaritymeasures.frechet_dist(p, q)
        out["pcm"][i] = similaritymeasures.pcm(p, q)
        out["curve_length"][i] = similaritymeasures.curve_length_measure(p, q)
        out["area"][i] = _area(p, q)
    return out


def _area(p: np.ndarray, q: np.ndarray) -> float:
    """Area between two curves; 0 for identical curves (the package fails on degenerate quads)."""
    if np.allclose(p, q):
        return 0.0
    try:
        return float(similaritymeasures.area_between_two_curves(p, q))
    except (ValueError, ZeroDivisionError, IndexError):
        return float("nan")
