"""How sure is a pooled PCC? Episode bootstrap from per-episode moments.

A test set of 8 episodes per task pools a few thousand samples, but the samples of one episode
share its tissue, view and path: the PCC pooled over them is uncertain by how much it would
change with other episodes, not other samples. This module resamples *episodes* with
replacement (the bootstrap over the units that were drawn at random) and recomputes the
pooled PCC, per component, for a 95 % bias-corrected and accelerated (BCa) interval, and
does the same for the difference of two estimators scored on the same episodes (paired:
both see the same resampled episodes).

Each episode is summarised by its moments per component (`EpisodeMoments`: sample count,
means, centred second moments and co-moment), from which the pooled PCC of any weighted set
of episodes follows exactly (the parallel-variance combination of Chan et al.), so the
resampling needs no raw samples: `estimator evaluate` stores the moments in metrics.json and
`estimator compare` works from two metrics files alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from statistics import NormalDist
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from estimator.observation import FloatArray
from estimator.signal_metrics import constant_from_moments, correlation

#: Episode resamples drawn by default, and the seed of their RNG (intervals are reproducible).
DEFAULT_RESAMPLES = 2000
DEFAULT_SEED = 0
#: Fewest episodes whose bootstrap interval is worth reporting: of 1 episode every resample
#: is that episode (an interval of width 0, A ahead in 0 or 100 % of them), of 2 there are
#: only 3 distinct resamples.
MIN_EPISODES = 3


class EpisodeMoments(NamedTuple):
    """One episode's moments of target y and estimate h, per component (C,).

    Attributes:
        n: Samples.
        mean_y, mean_h: Means.
        m2_y, m2_h: Sums of squared deviations from the episode's mean.
        c_yh: Sum of products of the deviations of y and h.
    """

    n: int
    mean_y: FloatArray
    mean_h: FloatArray
    m2_y: FloatArray
    m2_h: FloatArray
    c_yh: FloatArray

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (metrics.json's `per_episode[i].moments`)."""
        return {
            "n": int(self.n),
            "mean_target": self.mean_y.tolist(),
            "mean_estimate": self.mean_h.tolist(),
            "m2_target": self.m2_y.tolist(),
            "m2_estimate": self.m2_h.tolist(),
            "co_moment": self.c_yh.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EpisodeMoments:
        """Inverse of `to_dict`.

        Raises:
            ValueError: A field is missing, of unequal lengths, or not finite.
        """
        try:
            arrays = [
                np.asarray(d[k], np.float64)
                for k in ("mean_target", "mean_estimate", "m2_target", "m2_estimate", "co_moment")
            ]
            n = int(d["n"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"episode moments: missing or bad field ({e})") from None
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1 or arrays[0].ndim != 1:
            raise ValueError(f"episode moments: fields of unequal shapes {sorted(shapes)}")
        if n < 1 or not all(np.isfinite(a).all() for a in arrays):
            raise ValueError("episode moments: n < 1 or a value that is not finite")
        return cls(n, *arrays)


def episode_moments(y: npt.ArrayLike, y_hat: npt.ArrayLike) -> EpisodeMoments:
    """Moments of one episode's target and estimate, (M, C) each (or (M,))."""
    a, b = np.asarray(y, np.float64), np.asarray(y_hat, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"target {a.shape} and estimate {b.shape} differ in shape")
    if a.ndim == 1:
        a, b = a[:, None], b[:, None]
    if a.ndim != 2 or len(a) < 1:
        raise ValueError(f"expected (samples >= 1, components), got shape {a.shape}")
    my, mh = a.mean(axis=0), b.mean(axis=0)
    dy, dh = a - my, b - mh
    return EpisodeMoments(
        len(a), my, mh, (dy * dy).sum(axis=0), (dh * dh).sum(axis=0), (dy * dh).sum(axis=0)
    )


def _stack(moments: Sequence[EpisodeMoments]) -> tuple[FloatArray, ...]:
    if not moments:
        raise ValueError("no episodes")
    n = np.array([m.n for m in moments], np.float64)  # (E,)
    fields = [np.stack([getattr(m, f) for m in moments]) for f in EpisodeMoments._fields[1:]]
    return (n, *fields)  # (E,), then (E, C) each


def pooled_pcc(
    moments: Sequence[EpisodeMoments], weights: npt.ArrayLike | None = None
) -> FloatArray:
    """PCC per component over the samples of the episodes, each counted `weights` times.

    Args:
        moments: E episodes.
        weights: (E,) or (R, E) multiplicities (a bootstrap draw per row); None: once each.

    Returns:
        (C,) or (R, C); NaN where the pooled target is constant, 0.0 where only the pooled
        estimate is (the rule of `signal_metrics.pcc`).
    """
    n, my, mh, m2y, m2h, cyh = _stack(moments)
    w = np.ones(len(n)) if weights is None else np.asarray(weights, np.float64)
    single = w.ndim == 1
    w = np.atleast_2d(w)  # (R, E)
    wn = w * n  # (R, E) samples of each episode in the draw
    total = wn.sum(axis=1, keepdims=True)  # (R, 1)
    safe = np.where(total > 0, total, 1.0)  # a draw of no samples gives NaN below
    gy = (wn @ my) / safe  # (R, C) pooled means
    gh = (wn @ mh) / safe
    # squared / cross deviations of each episode's mean from the pooled mean: (R, E, C)
    ey, eh = my[None] - gy[:, None], mh[None] - gh[:, None]
    syy = w @ m2y + np.einsum("re,rec->rc", wn, ey * ey)
    shh = w @ m2h + np.einsum("re,rec->rc", wn, eh * eh)
    syh = w @ cyh + np.einsum("re,rec->rc", wn, ey * eh)
    # the constant-signal rule of `signal_metrics.correlation`: a target without spread (or a
    # draw of no samples) has no PCC, an estimate without spread scores 0.0
    y_const = constant_from_moments(total, gy, syy)
    r = correlation(syy, shh, syh, y_const, constant_from_moments(total, gh, shh))
    return r[0] if single else r


def _draws(n_episodes: int, resamples: int, seed: int) -> FloatArray:
    """(resamples, E) multiplicities of episodes drawn with replacement."""
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    rng = np.random.default_rng(seed)
    draws = rng.multinomial(n_episodes, np.full(n_episodes, 1.0 / n_episodes), size=resamples)
    return draws.astype(np.float64)


def _jackknife_weights(n_episodes: int) -> FloatArray:
    """(E, E) multiplicities leaving out one episode per row."""
    return 1.0 - np.eye(n_episodes)


def _bca(point: FloatArray, boot: FloatArray, jack: FloatArray, level: float) -> FloatArray:
    """(C, 2) bias-corrected and accelerated percentile interval (Efron 1987).

    Args:
        point: (C,) estimate on the episodes drawn.
        boot: (R, C) estimates on the resamples.
        jack: (E, C) estimates with one episode left out each.
        level: Coverage, e.g. 0.95.

    The plain percentile interval of a pooled PCC is biased here: a resample repeats some
    episodes and misses others (about 5 distinct of 8), so it pools fewer tissues and its PCC
    comes out higher than the one of the episodes drawn. BCa shifts the percentiles by that
    bias (z0) and by how the estimate's spread changes with its value (the acceleration a,
    from the jackknife). NaN where a component has no finite resample.
    """
    nd = NormalDist()
    out = np.full((boot.shape[1], 2), np.nan)
    for c in range(boot.shape[1]):
        b = boot[:, c][np.isfinite(boot[:, c])]
        if not len(b) or not np.isfinite(point[c]):
            continue
        below = (np.count_nonzero(b < point[c]) + 0.5 * np.count_nonzero(b == point[c])) / len(b)
        z0 = nd.inv_cdf(min(max(below, 0.5 / len(b)), 1.0 - 0.5 / len(b)))
        j = jack[:, c][np.isfinite(jack[:, c])]
        dev = j.mean() - j if len(j) else np.zeros(1)
        den = 6.0 * float((dev * dev).sum()) ** 1.5
        a = float((dev**3).sum()) / den if den > 0 else 0.0
        qs = []
        for z in (nd.inv_cdf(0.5 * (1.0 - level)), nd.inv_cdf(0.5 * (1.0 + level))):
            shifted = z0 + (z0 + z) / (1.0 - a * (z0 + z))
            qs.append(100.0 * nd.cdf(shifted))
        out[c] = np.percentile(b, qs)
    return out


def pcc_interval(
    moments: Sequence[EpisodeMoments],
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
    level: float = 0.95,
) -> FloatArray:
    """(C, 2) episode-bootstrap interval (BCa) of the pooled PCC."""
    boot = pooled_pcc(moments, _draws(len(moments), resamples, seed))
    jack = pooled_pcc(moments, _jackknife_weights(len(moments)))
    return _bca(pooled_pcc(moments), boot, jack, level)


class PairedDifference(NamedTuple):
    """PCC of A minus PCC of B on the same episodes, per component (C,).

    Attributes:
        pcc_a, pcc_b: Pooled PCC of each.
        difference: pcc_a - pcc_b.
        interval: (C, 2) episode-bootstrap interval (BCa) of the difference.
        share_a_better: Share of the resamples in which A's PCC exceeds B's.
        episodes: E.
        resamples: R.
    """

    pcc_a: FloatArray
    pcc_b: FloatArray
    difference: FloatArray
    interval: FloatArray
    share_a_better: FloatArray
    episodes: int
    resamples: int


def paired_difference(
    a: Sequence[EpisodeMoments],
    b: Sequence[EpisodeMoments],
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
    level: float = 0.95,
) -> PairedDifference:
    """Compare two estimators scored on the same episodes (in the same order).

    Raises:
        ValueError: The episode lists differ in length or in their targets.
    """
    if len(a) != len(b):
        raise ValueError(f"{len(a)} and {len(b)} episodes: not the same episodes")
    for k, (ma, mb) in enumerate(zip(a, b, strict=True)):
        same = ma.n == mb.n and np.allclose(ma.mean_y, mb.mean_y, rtol=1e-9, atol=1e-9)
        if not same or not np.allclose(ma.m2_y, mb.m2_y, rtol=1e-9, atol=1e-9):
            raise ValueError(f"episode {k}: the targets differ, not the same episode")
    draws = _draws(len(a), resamples, seed)
    ra, rb = pooled_pcc(a, draws), pooled_pcc(b, draws)
    d = ra - rb
    finite = np.isfinite(d)
    counted = finite.sum(axis=0)
    better = np.full(d.shape[1], np.nan)
    np.divide((finite & (d > 0)).sum(axis=0), counted, out=better, where=counted > 0)
    pa, pb = pooled_pcc(a), pooled_pcc(b)
    jw = _jackknife_weights(len(a))
    jack = pooled_pcc(a, jw) - pooled_pcc(b, jw)
    interval = _bca(pa - pb, d, jack, level)
    return PairedDifference(pa, pb, pa - pb, interval, better, len(a), resamples)
