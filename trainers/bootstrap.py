"""Confidence intervals by a bootstrap over scenes, for metrics that are ratios of per-scene sums.

nuScenes val holds 185 scenes of about 24 consecutive frames each, so its 3,790 records are not
independent: neighbouring frames of one scene share agents, map and manoeuvre. Resampling records would
treat them as independent and give intervals that are far too narrow. We resample **scenes**: each
bootstrap replicate draws S scenes with replacement (S = number of scenes) and recomputes the metric from
their summed numerators and denominators (an agent-weighted mean, as the metrics are defined).

Paired differences: when two models are scored on the same scenes, the same replicate weights are used
for both, so scene difficulty cancels in the difference (the interval of a difference is then much
narrower than the two intervals side by side).

Records come from `trainers.robustness.evaluate_attacks(..., records=...)`: per attacked row, its scene
name and the sums of the per-agent metrics over its scored agents (`agents` is the denominator).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

Records = Mapping[str, Sequence]  # {"scene": [...], "agents": [...], "<metric>": [...]} per row
DEFAULT_REPLICATES = 2000


def scene_sums(records: Records, keys: Sequence[str]) -> tuple[list[str], np.ndarray]:
    """(scene names sorted, sums [S, len(keys)]) of each key over each scene's rows."""
    names, scene = np.unique(np.asarray(records["scene"]), return_inverse=True)
    out = np.zeros((len(names), len(keys)))
    for j, key in enumerate(keys):
        np.add.at(out[:, j], scene, np.asarray(records[key], dtype=np.float64))
    return names.tolist(), out


def replicate_weights(num_scenes: int, replicates: int = DEFAULT_REPLICATES, seed: int = 0) -> np.ndarray:
    """[R, S] how often each scene is drawn in each replicate (multinomial, S draws with replacement)."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_scenes, np.full(num_scenes, 1.0 / num_scenes), size=replicates).astype(float)


def _aligned(parts: Sequence[Records], keys: Sequence[str]) -> tuple[list[str], list[np.ndarray]]:
    """Per-scene sums of each record set, on the scenes they share (error if the scene sets differ)."""
    sums = [scene_sums(r, keys) for r in parts]
    names = sums[0][0]
    for other, _ in sums[1:]:
        if other != names:
            missing = sorted(set(names) ^ set(other))[:5]
            raise ValueError(
                f"paired bootstrap needs the same scenes in every record set; they differ in {missing}"
            )
    return names, [s for _, s in sums]


def interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    lo, hi = np.nanquantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def percent_ci(e: Mapping[str, float]) -> str:
    """A ratio estimate ({value, lo, hi}, as fractions) with its CI, in percent: '+4.4 % [+1.7, +7.3]'."""
    return f"{100 * e['value']:+.1f} % [{100 * e['lo']:+.1f}, {100 * e['hi']:+.1f}]"


def bootstrap(
    parts: Sequence[Records],
    statistic: Callable[..., np.ndarray],
    metric: str,
    replicates: int = DEFAULT_REPLICATES,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, float]:
    """A statistic of agent-weighted means of `metric`, one mean per record set, with its bootstrap CI.

    `statistic(*means)` takes one array per record set (shape [R + 1]: the point estimate first, then
    the replicates) and returns an array of the same shape; every set shares the replicate weights.
    Returns {"value", "lo", "hi", "scenes", "replicates"}.
    """
    names, sums = _aligned(parts, [metric, "agents"])
    weights = np.vstack([np.ones(len(names)), replicate_weights(len(names), replicates, seed)])
    means = [(weights @ s[:, 0]) / np.maximum(weights @ s[:, 1], 1e-12) for s in sums]
    values = statistic(*means)
    lo, hi = interval(values[1:], level)
    return {"value": float(values[0]), "lo": lo, "hi": hi, "scenes": len(names), "replicates": replicates}


def benign_view(records: Records, metric: str) -> dict[str, Sequence]:
    """The records of an attacked evaluation with the same scenes' benign error (`benign/<metric>`, the
    unattacked prediction of those scenes) as `metric`: for changes and shares paired scene by scene."""
    return {"scene": records["scene"], "agents": records["agents"], metric: records[f"benign/{metric}"]}


def mean_ci(records: Records, metric: str, **kwargs) -> dict[str, float]:
    """The agent-weighted mean of `metric` over the records' scored agents, CI by scene bootstrap."""
    return bootstrap([records], lambda m: m, metric, **kwargs)


def paired_difference(a: Records, b: Records, metric: str, **kwargs) -> dict[str, float]:
    """mean(a) - mean(b) on the same scenes, CI from the same scene replicates for both."""
    return bootstrap([a, b], np.subtract, metric, **kwargs)


def share_of_gain(
    benign_attacked: np.ndarray, robust_attacked: np.ndarray, benign_clean: np.ndarray
) -> np.ndarray:
    """(A_benign - A_robust) / (A_benign - C_benign): the share of the Benign model's attack gain that a
    robust model removes (1: attacked as good as Benign's clean error); NaN where the attack gained
    nothing."""
    gain = benign_attacked - benign_clean
    return (benign_attacked - robust_attacked) / np.where(np.abs(gain) > 1e-12, gain, np.nan)


def relative_change(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a / b - 1, e.g. a robust row's clean cost against Benign."""
    return a / b - 1


def over_groups(statistic: Callable[..., np.ndarray], *sizes: int) -> Callable[..., np.ndarray]:
    """A bootstrap statistic over consecutive groups of record sets (e.g. the seeds of a row, then the
    seeds of Benign): each group's means are averaged over its sets, then `statistic(*group_means)`."""
    bounds = np.cumsum([0, *sizes])

    def grouped(*means: np.ndarray) -> np.ndarray:
        if len(means) != bounds[-1]:
            raise ValueError(f"expected {bounds[-1]} record sets (groups of {sizes}), got {len(means)}")
        return statistic(*(np.mean(means[a:b], 0) for a, b in zip(bounds[:-1], bounds[1:], strict=True)))

    return grouped


def gain_removed(
    benign_attacked: Records, robust_attacked: Records, benign_clean: Records, metric: str, **kwargs
) -> dict[str, float]:
    """`share_of_gain` of one Benign and one robust model, CI by paired scene bootstrap."""
    return bootstrap([benign_attacked, robust_attacked, benign_clean], share_of_gain, metric, **kwargs)
