"""The policy-side methods ``simple``, ``infer`` and ``train`` for a Python sampler, in numpy.

The controller sends each :class:`~seam_client.messages.InferenceRequest` with the committed
plan ``Y`` (frames ``[0, p)`` of the new chunk) and a weight per frame ``W``; the policy applies
the request's method while it denoises (docs/design.md §2, docs/protocol.md "InferenceRequest").
This module is the numpy twin of the Rust crate ``seam-policy`` (``policy/src/sampler.rs``,
``policy/src/weights.rs``, ``policy/src/model.rs``): the same weight schedules, the same
flow-matching Euler loop and the same per-step operations in the same order, checked against
the Rust sampler's golden outputs (``policy/tests/golden/methods.json``,
``python/tests/test_methods.py``).

Conventions (docs/design.md §2):

- flow time ``τ`` runs from 0 (noise) to 1 (data), ``x_τ = τ·x₁ + (1 − τ)·ε``;
- ``N`` Euler steps ``x ← x + v/N`` at ``τ_i = i/N``, ``i = 0 … N − 1`` (never at ``τ = 1``);
- ``x̂₁ = x_τ + (1 − τ)·v(x_τ, τ)`` is the predicted clean chunk;
- chunks are ``(H, DoF)`` arrays, or flat and frame-major (``x[j·DoF + d]``) with ``dof`` given.

The model is a callable ``velocity(x, tau) -> v`` (same shape as ``x``); ``infer`` also needs
``vjp(x, tau, cotangent) -> cotangentᵀ·∂x̂₁/∂x_τ``, the vector–Jacobian product **of the
predicted clean chunk** ``x̂₁`` (not of ``v``; :func:`denoised_vjp` converts one of ``v``, e.g.
from ``jax.vjp``, and :func:`torch_vjp` builds it with ``torch.autograd`` when PyTorch is
installed). :func:`respond` answers a whole request with a denoiser ``v(x, t, obs)``.

Only the standard library and numpy are needed; torch is imported lazily, by the torch
helpers alone.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any, Callable, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .messages import Method

__all__ = [
    "DEFAULT_BETA",
    "SCHEDULES",
    "METHODS",
    "SampleError",
    "method_name",
    "default_schedule",
    "schedule_weight",
    "weights",
    "guidance_weight",
    "optimal_step",
    "expand_prior",
    "simple_velocity",
    "infer_velocity",
    "InferStep",
    "train_prefix_frames",
    "frame_times",
    "prefix_mask",
    "sample_delay",
    "TrainBatch",
    "train_inputs",
    "sample",
    "respond",
    "delay_region_distance",
    "respond_checked",
    "denoised_vjp",
    "torch_velocity",
    "torch_vjp",
]

DEFAULT_BETA = 5.0
"""The RTC guidance cap β used when nothing else is configured (docs/design.md §2)."""

SCHEDULES = ("ones", "step", "linear", "exp")
"""The weight schedules (docs/design.md §2, "Weight schedules")."""

METHODS = ("none", "simple", "infer", "train")
"""What the policy does while denoising; ``none`` for the controller-side methods ``sync``,
``async`` and ``async-blend``, whose requests carry no plan."""

Velocity = Callable[[np.ndarray, Any], Any]
"""``velocity(x, tau) -> v``, ``v`` shaped like ``x`` (``tau`` a float, or a per-frame
array for ``train`` with ``per_frame_tau``)."""

Vjp = Callable[[np.ndarray, float, np.ndarray], Any]
"""``vjp(x, tau, cotangent) -> cotangentᵀ·∂x̂₁/∂x_τ``, shaped like ``x``."""


class SampleError(ValueError):
    """Why sampling (or answering a request) failed; ``kind`` is one of

    - ``"no_steps"``: zero denoising steps;
    - ``"prior_shape"``: the DoF count is zero or unknown or does not divide the chunk, or the
      plan is not a whole number of frames within the chunk;
    - ``"beta"``: the guidance cap β is negative or not finite;
    - ``"shape"``: a model returned an array of another size than the chunk;
    - ``"vjp_unsupported"``: ``infer`` without a vector–Jacobian product;
    - ``"non_finite"``: the sample is not finite;
    - ``"request"``: a request fails the checks of docs/protocol.md ("InferenceRequest");
    - ``"method"``: an unknown method or schedule.

    A ``ValueError``, so :func:`seam_client.serve` counts it as a policy error and leaves the
    request unanswered.
    """

    def __init__(self, kind: str, detail: str = "") -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind
        self.detail = detail


# ---------------------------------------------------------------------------------------
# Methods and schedules
# ---------------------------------------------------------------------------------------

_METHOD_OF_WIRE = {
    Method.Sync: "none",
    Method.Async: "none",
    Method.AsyncBlend: "none",
    Method.Simple: "simple",
    Method.Infer: "infer",
    Method.Train: "train",
}
_METHOD_ALIASES = {"sync": "none", "async": "none", "async-blend": "none", "asyncblend": "none"}


def method_name(method: Union[str, Method, int, None]) -> str:
    """The denoising method of ``method``: one of :data:`METHODS`.

    Accepts those names, the command-line names of all six methods (``sync``, ``async`` and
    ``async-blend`` sample plainly, as ``DenoiseMethod::of`` does in ``policy/src/chunk.rs``),
    a :class:`~seam_client.messages.Method` (or its wire number), or ``None`` (``none``).
    """
    if method is None:
        return "none"
    if isinstance(method, str):
        name = method.strip().lower()
        name = _METHOD_ALIASES.get(name, name)
        if name in METHODS:
            return name
        raise SampleError("method", f"unknown method {method!r}")
    try:
        return _METHOD_OF_WIRE[Method(int(method))]
    except ValueError as e:
        raise SampleError("method", f"unknown method {method!r}") from e


def default_schedule(method: Union[str, Method, int, None]) -> str:
    """The schedule the controller pairs with ``method``: ``simple`` linear, ``infer`` exp,
    ``train`` step, ``none`` ones (docs/design.md §2)."""
    return {"none": "ones", "simple": "linear", "infer": "exp", "train": "step"}[method_name(method)]


def _linear(i: int, start: int, end: int) -> float:
    """``clip((start − 1 − i)/(end − start + 1) + 1, 0, 1)`` for ``start ≤ end``, ``i < end``."""
    num = float(start) - 1.0 - float(i)
    den = float(max(end - start, 0)) + 1.0
    return min(max(num / den + 1.0, 0.0), 1.0)


def _check_schedule(schedule: str) -> str:
    name = str(schedule).strip().lower()
    if name not in SCHEDULES:
        raise SampleError("method", f"unknown weight schedule {schedule!r} (expected ones, step, linear or exp)")
    return name


def schedule_weight(schedule: str, i: int, h: int, s: int, d_est: int) -> float:
    """The weight of frame ``i`` in a chunk of ``h`` frames, execution horizon ``s``, planned
    delay ``d_est`` (docs/design.md §2): ``end = h − s`` (0 if ``s > h``), ``start =
    min(d_est, end)``, 0 from ``end`` on; ``ones`` 1, ``step`` 1 for ``i < start``, ``linear``
    ``clip((start − 1 − i)/(end − start + 1) + 1, 0, 1)``, ``exp`` ``c·(e^c − 1)/(e − 1)``
    with ``c = linear(i)`` (clamped to 1 against the rounding of ``e``)."""
    name = _check_schedule(schedule)
    end = max(int(h) - int(s), 0)
    start = min(int(d_est), end)
    if i >= end:
        return 0.0
    if name == "ones":
        return 1.0
    if name == "step":
        return 1.0 if i < start else 0.0
    c = _linear(i, start, end)
    if name == "linear":
        return c
    return min(c * (math.exp(c) - 1.0) / (math.e - 1.0), 1.0)


def weights(schedule: str, h: int, s: int, d_est: int, end: Optional[int] = None) -> np.ndarray:
    """The ``(h,)`` weight vector of ``schedule`` (one of :data:`SCHEDULES`), float64.

    ``start = d_est`` and ``end = h − s``, or ``end`` when given and shorter: the committed
    plan's length, so that the ramp ends with a plan shorter than the overlap instead of
    dropping to 0 at its end (docs/design.md §2; docs/protocol.md "InferenceRequest").
    ``start = min(start, end)``; every weight is 0 from ``end`` on. For ``linear`` with start 2,
    end 6, H 10: ``1 1 0.8 0.6 0.4 0.2 0 0 0 0``.

    The controller computes the same values in f32 and sends them as f32; a request's
    weights are these rounded to float32.
    """
    h, s, d_est = int(h), int(s), int(d_est)
    if h < 0 or s < 0 or d_est < 0:
        raise SampleError("method", f"h {h}, s {s} and d_est {d_est} must be non-negative")
    if end is not None:
        end = int(end)
        if end < 0:
            raise SampleError("method", f"end {end} must be non-negative")
        if end < max(h - s, 0):
            s = h - end
    return np.array([schedule_weight(schedule, i, h, s, d_est) for i in range(h)], dtype=np.float64)


# ---------------------------------------------------------------------------------------
# The per-step operations
# ---------------------------------------------------------------------------------------


def guidance_weight(tau: float, beta: float) -> float:
    """RTC's guidance weight ``min(β, (τ² + (1 − τ)²)/(τ·(1 − τ)))``; β at ``τ = 0``, at
    ``τ = 1`` and for a non-finite ``τ``, where the unclipped term is unbounded or undefined."""
    tau = float(tau)
    beta = float(beta)
    if not (0.0 < tau < 1.0):
        return beta
    one_m = 1.0 - tau
    den = tau * one_m
    if den == 0.0:
        return beta
    q = (tau * tau + one_m * one_m) / den
    return min(q, beta) if math.isfinite(q) else beta


def optimal_step(g: np.ndarray, jg: np.ndarray, w: np.ndarray) -> float:
    """The least-squares step ``α = ‖g‖² / Σ W·(Jg)²`` along the guidance ``g``: ``x̂₁`` moves by
    ``α·Jg`` and the linearised weighted error ``½‖Y − x̂₁ − α·Jg‖²_W`` is least there.
    Infinite when the denominator is not positive or ``‖g‖²`` is not finite (nothing to
    overshoot). RTC's gain is capped at ``N·α`` (docs/design.md §2)."""
    g = np.asarray(g, dtype=np.float64).reshape(-1)
    jg = np.asarray(jg, dtype=np.float64).reshape(-1)
    w = np.asarray(w, dtype=np.float64).reshape(-1)
    num = float(np.sum(g * g))
    den = float(np.sum(w * jg * jg))
    if den > 0.0 and math.isfinite(num):
        return num / den
    return math.inf


def expand_prior(plan: Any, plan_weights: Any, dim: int, dof: int) -> Tuple[np.ndarray, np.ndarray]:
    """Per-element weights and targets ``(W, Y)``, each ``(dim,)``, of a plan over the first
    ``len(plan)/dof`` frames with a weight per frame: elements beyond the plan, or of frames
    beyond ``plan_weights``, weigh 0 (and target 0).

    Raises :class:`SampleError` ``prior_shape`` if ``dof`` is not positive or does not divide
    ``dim``, or the plan is not a whole number of frames within ``dim``.
    """
    dim, dof = int(dim), int(dof)
    y_plan = np.asarray(plan if plan is not None else [], dtype=np.float64).reshape(-1)
    w_frames = np.asarray(plan_weights if plan_weights is not None else [], dtype=np.float64).reshape(-1)
    if dof <= 0 or dim % dof or y_plan.size % dof or y_plan.size > dim:
        raise SampleError(
            "prior_shape", f"plan of {y_plan.size} values for a chunk of {dim} values with {dof} DoF"
        )
    frames = y_plan.size // dof
    wf = np.zeros(frames, dtype=np.float64)
    n = min(frames, w_frames.size)
    wf[:n] = w_frames[:n]
    w = np.zeros(dim, dtype=np.float64)
    y = np.zeros(dim, dtype=np.float64)
    w[: y_plan.size] = np.repeat(wf, dof)
    y[: y_plan.size] = y_plan
    return w, y


def simple_velocity(v: np.ndarray, x: np.ndarray, tau: float, w: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``simple``'s step: the predicted clean chunk blended with the plan,
    ``x̂₁' = W·Y + (1 − W)·x̂₁``, and the velocity re-derived from it,
    ``v' = (1 − W)·v + W·(Y − x_τ)/(1 − τ)`` wherever ``W ≠ 0`` (elsewhere ``v`` unchanged).
    Flat ``(dim,)`` arrays; ``τ < 1``. Returns a new array."""
    one_m = 1.0 - float(tau)
    out = np.array(v, dtype=np.float64)
    m = w != 0.0
    out[m] = (1.0 - w[m]) * out[m] + w[m] * (y[m] - x[m]) / one_m
    return out


class InferStep(NamedTuple):
    """What :func:`infer_velocity` did at one step."""

    v: np.ndarray
    """The guided velocity ``v + r·g``."""
    r: float
    """The gain applied, ``min(rtc, n_alpha)``."""
    rtc: float
    """RTC's weight ``min(β, (τ² + (1 − τ)²)/(τ(1 − τ)))``."""
    n_alpha: float
    """``N·α``, the least-squares cap (may be infinite)."""
    g: np.ndarray
    """The guidance direction ``eᵀ·∂x̂₁/∂x_τ``."""


def infer_velocity(
    v: np.ndarray,
    x: np.ndarray,
    tau: float,
    w: np.ndarray,
    y: np.ndarray,
    steps: int,
    beta: float,
    vjp: Callable[[np.ndarray], np.ndarray],
    jvp: Optional[Callable[[np.ndarray], np.ndarray]] = None,
) -> InferStep:
    """``infer``'s step (RTC guidance, docs/design.md §2), on flat ``(dim,)`` arrays:

    1. ``x̂₁ = x_τ + (1 − τ)·v``, ``e = (Y − x̂₁)⊙W``;
    2. ``g = vjp(e) = eᵀ·∂x̂₁/∂x_τ``;
    3. ``Jg = vjp(g)``: a second vector–Jacobian product, as the Rust sampler computes it
       (``∂x̂₁/∂x_τ = (τ/(1 − τ)²)·Cov[x₁ | x_τ]`` is symmetric for an exact flow-matching
       model); with ``jvp`` given, ``Jg = jvp(g)`` instead (a true Jacobian–vector product,
       for a learned model whose Jacobian is not quite symmetric: this departs from the Rust
       sampler);
    4. ``r = min(guidance_weight(τ, β), N·α)`` with ``α = ‖g‖²/Σ W·(Jg)²``
       (:func:`optimal_step`);
    5. ``v ← v + r·g``.

    ``vjp`` and ``jvp`` take and return flat arrays at this step's ``(x_τ, τ)``.
    """
    tau = float(tau)
    one_m = 1.0 - tau
    x1 = x + one_m * v
    e = (y - x1) * w
    g = np.array(vjp(e), dtype=np.float64).reshape(-1)
    if g.size != x.size:
        raise SampleError("shape", f"vjp returned {g.size} values for a chunk of {x.size}")
    jg = np.array((jvp if jvp is not None else vjp)(g), dtype=np.float64).reshape(-1)
    if jg.size != x.size:
        raise SampleError("shape", f"second product returned {jg.size} values for a chunk of {x.size}")
    rtc = guidance_weight(tau, beta)
    n_alpha = float(steps) * optimal_step(g, jg, w)
    r = min(rtc, n_alpha)
    return InferStep(v + r * g, r, rtc, n_alpha, g)


# ---------------------------------------------------------------------------------------
# train: prefix conditioning
# ---------------------------------------------------------------------------------------


def train_prefix_frames(d_est: int, plan_frames: int, h: int) -> int:
    """Frames of the chunk that ``train`` fixes to the plan: ``p = min(d_est, plan frames, h)``
    (docs/protocol.md "InferenceRequest"; ``sample_method`` in ``policy/src/model.rs``)."""
    return max(0, min(int(d_est), int(plan_frames), int(h)))


def frame_times(h: int, prefix_frames: Any, tau: Any) -> np.ndarray:
    """Per-frame flow time of a prefix-conditioned chunk: 1 (clean data) on frames
    ``[0, prefix_frames)``, ``tau`` elsewhere. ``prefix_frames`` and ``tau`` may be arrays of
    one batch shape ``B``; the result is ``B + (h,)``. This is the time a model trained with
    :func:`train_inputs` sees, at training and at inference."""
    mask = prefix_mask(h, prefix_frames)
    t = np.asarray(tau, dtype=np.float64)[..., None]
    return np.where(mask, 1.0, t)


def prefix_mask(h: int, delay: Any, s: Optional[int] = None) -> np.ndarray:
    """Which frames a prefix-conditioned model is conditioned on for delay ``delay``:
    ``mask[..., i] = i < delay`` (``delay`` clamped to ``h − s`` when ``s`` is given, as the
    ``step`` schedule's start is; then ``weights("step", h, s, delay) == mask``).

    ``delay`` may be an int or an integer array of batch shape ``B``; the result is a boolean
    array of shape ``B + (h,)``. At inference the conditioned frames are the committed plan;
    in training they are the ground truth, given at flow time 1 and left out of the loss
    (:func:`train_inputs`).
    """
    h = int(h)
    d = np.asarray(delay)
    if d.dtype.kind not in "iu":
        if not np.all(np.isfinite(d)) or np.any(d != np.floor(d)):
            raise SampleError("method", "delays must be whole numbers of frames")
        d = d.astype(np.int64)
    if np.any(d < 0):
        raise SampleError("method", "delays must be non-negative")
    if s is not None:
        d = np.minimum(d, max(h - int(s), 0))
    return np.arange(h) < d[..., None]


def sample_delay(
    rng: Any,
    d_max: int,
    *,
    d_min: int = 0,
    probs: Optional[Sequence[float]] = None,
    size: Any = None,
) -> Any:
    """Delays (frames) for training a prefix-conditioned model: integers in
    ``[d_min, d_max]``, uniform, or with probabilities ``probs`` (``d_max − d_min + 1`` of
    them, e.g. a histogram of the delays a deployment measured); one int, or an array of
    shape ``size``.

    At inference ``train`` conditions on ``p = min(d_est, plan frames)`` frames
    (:func:`train_prefix_frames`), and the committed plan reaches at most ``h − s`` frames, so
    ``d_max = h − s`` covers every prefix a request can ask for; ``d_est`` is the controller's
    planned delay (fixed, or following the measured median, docs/design.md §1). ``rng`` is a
    ``numpy.random.Generator``, an int seed or ``None``.
    """
    gen = _generator(rng)
    d_min, d_max = int(d_min), int(d_max)
    if d_min < 0 or d_max < d_min:
        raise SampleError("method", f"delay range [{d_min}, {d_max}] is empty or negative")
    values = np.arange(d_min, d_max + 1)
    if probs is None:
        out = gen.integers(d_min, d_max + 1, size=size)
    else:
        p = np.asarray(probs, dtype=np.float64).reshape(-1)
        if p.size != values.size or not np.all(np.isfinite(p)) or np.any(p < 0) or p.sum() <= 0:
            raise SampleError("method", f"probs must be {values.size} non-negative values, not all 0")
        out = gen.choice(values, size=size, p=p / p.sum())
    return int(out) if size is None else np.asarray(out, dtype=np.int64)


class TrainBatch(NamedTuple):
    """The inputs and targets of one flow-matching training step of a prefix-conditioned
    model (:func:`train_inputs`)."""

    x_tau: np.ndarray
    """``B + (H, DoF)``: the ground truth on the conditioned frames, bit for bit;
    ``τ·x₁ + (1 − τ)·ε`` elsewhere."""
    tau_frames: np.ndarray
    """``B + (H,)``: the flow time per frame, 1 on the conditioned frames."""
    target: np.ndarray
    """``B + (H, DoF)``: the velocity target ``x₁ − ε``."""
    loss_mask: np.ndarray
    """``B + (H,)``: 1 on the frames the loss counts (not conditioned), 0 on the prefix."""
    prefix: np.ndarray
    """``B + (H,)`` booleans: the conditioned frames (:func:`prefix_mask`)."""


def train_inputs(x1: Any, noise: Any, tau: Any, delay: Any, s: Optional[int] = None) -> TrainBatch:
    """One training example (or batch) for ``train``'s prefix-conditioned model.

    ``x1`` (ground-truth chunks) and ``noise`` are ``B + (H, DoF)``; ``tau`` and ``delay``
    (e.g. from :func:`sample_delay`) are scalars or of batch shape ``B``. Frames
    ``[0, delay)`` (:func:`prefix_mask`) are the ground truth at flow time 1 and are left out
    of the loss; the rest is noised as usual. The loss is
    ``Σ loss_mask·‖v(x_tau, tau_frames) − target‖² / Σ loss_mask`` (per frame, summed over the
    DoFs). At inference :func:`sample` with ``method="train"`` feeds the model the committed
    plan on those frames the same way (``per_frame_tau=True`` passes ``tau_frames``).
    """
    x1 = np.asarray(x1, dtype=np.float64)
    noise = np.asarray(noise, dtype=np.float64)
    if x1.shape != noise.shape or x1.ndim < 2:
        raise SampleError("shape", f"x1 {x1.shape} and noise {noise.shape} must be the same (..., H, DoF)")
    h = x1.shape[-2]
    batch = x1.shape[:-2]
    mask = np.broadcast_to(prefix_mask(h, delay, s), batch + (h,))
    t = np.broadcast_to(np.asarray(tau, dtype=np.float64), batch)
    noised = t[..., None, None] * x1 + (1.0 - t[..., None, None]) * noise
    x_tau = np.where(mask[..., None], x1, noised)
    tau_frames = np.where(mask, 1.0, t[..., None])
    return TrainBatch(x_tau, tau_frames, x1 - noise, (~mask).astype(np.float64), mask.copy())


# ---------------------------------------------------------------------------------------
# The sampler
# ---------------------------------------------------------------------------------------


def _generator(rng: Any) -> Any:
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    return rng


def _flat(values: Any, dim: int, what: str) -> np.ndarray:
    out = np.array(values, dtype=np.float64).reshape(-1)
    if out.size != dim:
        raise SampleError("shape", f"{what} returned {out.size} values for a chunk of {dim}")
    return out


def sample(
    velocity: Velocity,
    x0: Any,
    steps: int,
    method: Union[str, Method, int, None] = "none",
    plan: Any = None,
    weights: Any = None,
    *,
    vjp: Optional[Vjp] = None,
    jvp: Optional[Vjp] = None,
    beta: float = DEFAULT_BETA,
    d_est: Optional[int] = None,
    dof: Optional[int] = None,
    per_frame_tau: bool = False,
    trace: Optional[List[dict]] = None,
) -> np.ndarray:
    """Draws one chunk with ``steps`` Euler steps from the initial noise ``x0``, applying
    ``method``; the numpy twin of ``integrate`` in ``policy/src/sampler.rs`` (and of
    ``train`` in ``policy/src/model.rs``).

    At ``τ_i = i/N`` for ``i = 0 … N − 1``: ``v = velocity(x, τ_i)``, then the method's step,
    then ``x ← x + v/N``:

    - ``none``: nothing (``plan`` and ``weights`` are ignored);
    - ``simple``: :func:`simple_velocity` with the plan and weights;
    - ``infer``: :func:`infer_velocity` (needs ``vjp``; ``beta`` the cap β);
    - ``train``: the first ``p = min(d_est, plan frames, H)`` frames are the plan, bit for bit,
      from the start: ``velocity`` sees them in ``x`` (at flow time 1: with
      ``per_frame_tau=True`` it gets :func:`frame_times` instead of the scalar ``τ``) and its
      velocity there is ignored; the other frames follow the model, which is assumed to be
      prefix-conditioned (:func:`train_inputs`). ``weights`` are ignored, as in Rust; ``d_est``
      is required.

    ``x0`` is ``(H, DoF)``, or flat and frame-major with ``dof`` given (or taken from a 2-D
    ``plan``); ``velocity``, ``vjp`` and ``jvp`` get and return arrays of ``x0``'s shape
    (``vjp(x, tau, cotangent)``: see the module docstring). ``plan`` covers frames ``[0, p)``
    (``(p, DoF)`` or flat), ``weights`` one value per frame (frames beyond it, or beyond the
    plan, weigh 0). ``trace``, if given, receives one dict per step (``tau``, and for infer
    ``r``, ``rtc``, ``n_alpha``).

    Returns the sample in ``x0``'s shape (float64). Raises :class:`SampleError`, in the Rust
    sampler's order: ``no_steps``, ``prior_shape`` (with ``beta`` checked first for infer),
    ``vjp_unsupported``, ``shape``, ``non_finite``.
    """
    name = method_name(method)
    steps = int(steps)
    if steps <= 0:
        raise SampleError("no_steps", "zero denoising steps")
    x = np.array(x0, dtype=np.float64)
    shape = x.shape
    plan_arr = None if plan is None else np.asarray(plan, dtype=np.float64)
    if x.ndim == 2:
        if dof is not None and int(dof) != shape[1]:
            raise SampleError("prior_shape", f"dof {dof} but x0 has {shape[1]} values per frame")
        dof = shape[1]
    elif x.ndim == 1:
        if dof is None and plan_arr is not None and plan_arr.ndim == 2:
            dof = plan_arr.shape[1]
    else:
        raise SampleError("shape", f"x0 must be (H, DoF) or flat, not {shape}")
    x = x.reshape(-1)
    dim = x.size
    n = float(steps)

    def call_velocity(t: Any) -> np.ndarray:
        return _flat(velocity(x.reshape(shape).copy(), t), dim, "velocity")

    if name == "train":
        if d_est is None:
            raise SampleError("prior_shape", "train needs d_est")
        if dof is None or int(dof) <= 0 or dim % int(dof):
            raise SampleError("prior_shape", f"dof {dof} does not divide a chunk of {dim} values")
        dof = int(dof)
        y_plan = np.zeros(0) if plan_arr is None else plan_arr.reshape(-1)
        if y_plan.size % dof or y_plan.size > dim:
            raise SampleError("prior_shape", f"plan of {y_plan.size} values for {dim} values with {dof} DoF")
        h = dim // dof
        p = train_prefix_frames(d_est, y_plan.size // dof, h)
        k = p * dof
        x[:k] = y_plan[:k]
        if p < h:
            times = None
            for i in range(steps):
                tau = i / n
                if per_frame_tau:
                    times = frame_times(h, p, tau)
                v = call_velocity(times if per_frame_tau else tau)
                x[k:] += v[k:] / n
                if trace is not None:
                    trace.append({"tau": tau})
        if not np.all(np.isfinite(x)):
            raise SampleError("non_finite", "the sample is not finite")
        return x.reshape(shape)

    w = y = None
    if name in ("simple", "infer"):
        if name == "infer":
            beta = float(beta)
            if not (math.isfinite(beta) and beta >= 0.0):
                raise SampleError("beta", f"guidance cap beta {beta} negative or not finite")
        if dof is None:
            raise SampleError("prior_shape", "dof unknown: give a 2-D x0 or plan, or dof")
        w, y = expand_prior(plan_arr, weights, dim, int(dof))
        if name == "infer" and vjp is None:
            raise SampleError("vjp_unsupported", "infer needs a vector-Jacobian product (vjp)")

    for i in range(steps):
        tau = i / n
        v = call_velocity(tau)
        step: dict = {"tau": tau}
        if name == "simple":
            v = simple_velocity(v, x, tau, w, y)
        elif name == "infer":
            xs = x.reshape(shape).copy()

            def vjp_at(c: np.ndarray, _xs: np.ndarray = xs, _tau: float = tau) -> np.ndarray:
                return _flat(vjp(_xs, _tau, c.reshape(shape)), dim, "vjp")  # type: ignore[misc]

            jvp_at = None
            if jvp is not None:

                def jvp_at(c: np.ndarray, _xs: np.ndarray = xs, _tau: float = tau) -> np.ndarray:
                    return _flat(jvp(_xs, _tau, c.reshape(shape)), dim, "jvp")  # type: ignore[misc]

            res = infer_velocity(v, x, tau, w, y, steps, beta, vjp_at, jvp_at)
            v = res.v
            step.update(r=res.r, rtc=res.rtc, n_alpha=res.n_alpha)
        x += v / n
        if trace is not None:
            trace.append(step)
    if not np.all(np.isfinite(x)):
        raise SampleError("non_finite", "the sample is not finite")
    return x.reshape(shape)


# ---------------------------------------------------------------------------------------
# Answering a request
# ---------------------------------------------------------------------------------------

Denoiser = Callable[[np.ndarray, Any, Any], Any]
"""``denoiser(x, t, obs) -> v`` for an ``(H, DoF)`` chunk ``x`` at flow time ``t``."""


def respond(
    request: Any,
    denoiser: Denoiser,
    steps: int,
    rng: Any = None,
    *,
    vjp: Optional[Callable[..., Any]] = None,
    jvp: Optional[Callable[..., Any]] = None,
    obs: Any = None,
    beta: float = DEFAULT_BETA,
    per_frame_tau: bool = False,
    trace: Optional[List[dict]] = None,
) -> np.ndarray:
    """The ``(H, DoF)`` frames answering ``request``, drawn with ``steps`` Euler steps and the
    request's method applied with its plan and weights (``ReferencePolicy::respond`` in
    ``policy/src/model.rs``; docs/protocol.md "InferenceRequest"). Send them with
    ``client.send_chunk(request.request_id, request.t_obs_us, frames)`` or
    :meth:`seam_client.messages.Chunk.from_frames`.

    ``request`` is a decoded :class:`~seam_client.messages.InferenceRequest` (flat float32
    plan) or a :class:`~seam_client.client.Request` (``(p, DoF)`` plan): ``state`` gives the
    DoF, ``h`` the frames, ``method`` the method (``Sync``, ``Async``, ``AsyncBlend``: plain
    sampling), ``plan``, ``weights`` and ``d_est`` the committed plan. The request is checked
    as the Rust policy checks it (plan a whole number of frames, at most ``h``; weights empty
    or ``h`` values in ``[0, 1]``; every value finite; ``SampleError`` ``request`` otherwise).

    ``denoiser(x, t, obs)`` is the model's velocity; ``obs`` is what it conditions on (by
    default the request itself: ``state``, ``t_obs_us``; a policy passes its own observation,
    e.g. the camera frames it captured at ``t_obs_us``). ``infer`` needs
    ``vjp(x, t, obs, cotangent)``, the vector–Jacobian product of ``x̂₁`` (or a ``vjp``
    attribute of ``denoiser`` with that signature; :func:`torch_vjp` builds one), ``jvp``
    optionally (see :func:`infer_velocity`). ``rng`` draws the initial noise
    (``rng.standard_normal((H, DoF))``): a ``numpy.random.Generator``, an int seed or
    ``None``. ``per_frame_tau`` and ``trace`` as in :func:`sample`.
    """
    state = np.asarray(request.state, dtype=np.float64).reshape(-1)
    dof = state.size
    h = int(request.h)
    plan = np.asarray(request.plan, dtype=np.float64).reshape(-1)
    plan_weights = np.asarray(request.weights, dtype=np.float64).reshape(-1)
    name = method_name(request.method)
    if dof == 0:
        raise SampleError("request", "empty state")
    if h <= 0:
        raise SampleError("request", "h must be at least 1")
    if plan.size % dof or plan.size // dof > h:
        raise SampleError("request", f"plan of {plan.size} values is not a whole number of frames within {h}")
    if plan_weights.size not in (0, h):
        raise SampleError("request", f"{plan_weights.size} weights for {h} frames")
    finite = bool(np.all(np.isfinite(state)) and np.all(np.isfinite(plan)))
    weights_ok = bool(np.all(np.isfinite(plan_weights)) and np.all((plan_weights >= 0.0) & (plan_weights <= 1.0)))
    beta_ok = name != "infer" or (math.isfinite(float(beta)) and float(beta) >= 0.0)
    if not (finite and weights_ok and beta_ok):
        raise SampleError("request", "non-finite or out-of-range value in the request")
    if obs is None:
        obs = request
    x0 = np.asarray(_generator(rng).standard_normal((h, dof)), dtype=np.float64).reshape(h, dof)

    def velocity(x: np.ndarray, t: Any) -> Any:
        return denoiser(x, t, obs)

    bound_vjp = bound_jvp = None
    if name == "infer":
        raw_vjp = vjp if vjp is not None else getattr(denoiser, "vjp", None)
        if raw_vjp is None:
            raise SampleError("vjp_unsupported", "infer needs vjp(x, t, obs, cotangent)")

        def bound_vjp(x: np.ndarray, t: float, c: np.ndarray) -> Any:
            return raw_vjp(x, t, obs, c)  # type: ignore[misc]

        if jvp is not None:

            def bound_jvp(x: np.ndarray, t: float, c: np.ndarray) -> Any:
                return jvp(x, t, obs, c)

    return sample(
        velocity,
        x0,
        steps,
        name,
        plan.reshape(-1, dof),
        plan_weights,
        vjp=bound_vjp,
        jvp=bound_jvp,
        beta=beta,
        d_est=int(request.d_est),
        per_frame_tau=per_frame_tau,
        trace=trace,
    )


def delay_region_distance(plan: Any, d_est: int, unconditioned: Any, dof: int) -> float:
    """How far the committed ``plan`` lies from an ``unconditioned`` chunk (the model's own
    prediction from the new observation, sampled without the plan) over the delay region:
    the RMS difference, in the action's units, over the first ``min(d_est, plan frames)``
    frames and every DoF; 0 for an empty plan. The frames a ``train`` policy imposes: when
    the world changed between the plan's observation and this one, they are where the
    policy would no longer go (docs/design.md, "Divergence")."""
    y = np.asarray(plan, dtype=np.float64).reshape(-1, dof)
    x = np.asarray(unconditioned, dtype=np.float64).reshape(-1, dof)
    p = train_prefix_frames(d_est, y.shape[0], x.shape[0])
    if p == 0:
        return 0.0
    return float(np.sqrt(np.mean((y[:p] - x[:p]) ** 2)))


def respond_checked(
    request: Any, denoiser: Denoiser, steps: int, rng: Any = None, *, threshold: float, **kwargs: Any
) -> Tuple[np.ndarray, bool]:
    """:func:`respond` with divergence handling: the chunk is also sampled plainly (as
    ``Async``, with the same initial noise: one more sampling run), and when the committed
    plan lies farther than ``threshold`` from it over the delay region
    (:func:`delay_region_distance`, action units) the plain chunk is returned with ``True``,
    to be sent marked (``client.send_chunk(..., diverged=True)``); otherwise the method's
    chunk with ``False``. A request without a plan, or of a controller-side method, is
    answered as :func:`respond` answers it, unmarked. ``kwargs`` go to :func:`respond`."""
    if not (math.isfinite(float(threshold)) and float(threshold) >= 0.0):
        raise SampleError("request", "threshold must be finite and non-negative")
    seed = int(_generator(rng).integers(2**63))
    name = method_name(request.method)
    plan = np.asarray(request.plan, dtype=np.float64).reshape(-1)
    if name == "none" or plan.size == 0:
        return respond(request, denoiser, steps, np.random.default_rng(seed), **kwargs), False
    plain = SimpleNamespace(
        state=request.state, h=request.h, d_est=request.d_est, method="async", plan=[], weights=[]
    )
    kwargs.setdefault("obs", request)
    free = respond(plain, denoiser, steps, np.random.default_rng(seed), **kwargs)
    dof = np.asarray(request.state).size
    if delay_region_distance(plan, int(request.d_est), free, dof) > float(threshold):
        return free, True
    return respond(request, denoiser, steps, np.random.default_rng(seed), **kwargs), False


# ---------------------------------------------------------------------------------------
# Vector–Jacobian products from autodiff frameworks
# ---------------------------------------------------------------------------------------


def denoised_vjp(velocity_vjp: Callable[..., Any]) -> Callable[..., np.ndarray]:
    """The vector–Jacobian product of ``x̂₁ = x + (1 − τ)·v`` from one of ``v``:
    ``cᵀ∂x̂₁/∂x = c + (1 − τ)·cᵀ∂v/∂x``.

    ``velocity_vjp(x, tau, *extra, cotangent)`` returns ``cotangentᵀ·∂v/∂x``; the result takes
    the same arguments (so it serves :func:`sample` with no ``extra`` and :func:`respond` with
    ``obs``). With JAX, for instance::

        def velocity_vjp(x, tau, c):
            _, pullback = jax.vjp(lambda z: model(z, tau), x)
            return np.asarray(pullback(c)[0])
    """

    def vjp(x: Any, tau: float, *rest: Any) -> np.ndarray:
        if not rest:
            raise TypeError("vjp(x, tau, [extra...,] cotangent)")
        c = np.asarray(rest[-1], dtype=np.float64)
        return c + (1.0 - float(tau)) * np.asarray(velocity_vjp(x, tau, *rest), dtype=np.float64)

    return vjp


def _torch() -> Any:
    try:
        import torch  # noqa: PLC0415 - optional, imported only when a torch helper is used
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the torch helpers of seam_client.methods need PyTorch (pip install torch)") from e
    return torch


def torch_velocity(velocity_fn: Callable[..., Any], *, dtype: Any = None, device: Any = None) -> Callable[..., np.ndarray]:
    """A numpy velocity from a torch one: ``velocity_fn(x_tensor, tau, *extra) -> tensor``
    becomes ``velocity(x, tau, *extra) -> ndarray`` (float64), evaluated without gradients.
    ``dtype`` and ``device`` place ``x`` (default: torch's default dtype, the CPU)."""

    def velocity(x: Any, tau: Any, *extra: Any) -> np.ndarray:
        torch = _torch()
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64), device=device)
        xt = xt.to(dtype if dtype is not None else torch.get_default_dtype())
        with torch.no_grad():
            v = velocity_fn(xt, tau, *extra)
        return v.detach().to("cpu", torch.float64).numpy()

    return velocity


def torch_vjp(velocity_fn: Callable[..., Any], *, dtype: Any = None, device: Any = None) -> Callable[..., np.ndarray]:
    """The vector–Jacobian product of ``x̂₁ = x + (1 − τ)·v`` through ``torch.autograd``:
    ``velocity_fn(x_tensor, tau, *extra) -> tensor`` (a torch module's forward) becomes
    ``vjp(x, tau, *extra, cotangent) -> ndarray``, ``cotangentᵀ·∂x̂₁/∂x`` in float64: the
    ``vjp`` of :func:`sample` (no ``extra``) and of :func:`respond` (``obs``).

    PyTorch is imported when the product is first evaluated, not before; it is never needed
    by the rest of the module. ``dtype`` and ``device`` as in :func:`torch_velocity`.
    """

    def vjp(x: Any, tau: float, *rest: Any) -> np.ndarray:
        if not rest:
            raise TypeError("vjp(x, tau, [extra...,] cotangent)")
        torch = _torch()
        *extra, cot = rest
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64), device=device)
        xt = xt.to(dtype if dtype is not None else torch.get_default_dtype()).detach().requires_grad_(True)
        with torch.enable_grad():
            v = velocity_fn(xt, tau, *extra)
            x1 = xt + (1.0 - float(tau)) * v
            ct = torch.as_tensor(np.asarray(cot, dtype=np.float64), device=x1.device).to(x1.dtype).reshape(x1.shape)
            (g,) = torch.autograd.grad(x1, xt, grad_outputs=ct)
        return g.detach().to("cpu", torch.float64).numpy()

    return vjp
