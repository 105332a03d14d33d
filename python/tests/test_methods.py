"""seam_client.methods against the Rust sampler: the golden file written by
``policy/tests/golden_methods.rs`` (``policy/tests/golden/methods.json``) holds both denoisers
as data (a linear velocity field and a Gaussian mixture over trajectories), fixed noise, plans,
weights and steps, and the Rust outputs of ``none``, ``simple``, ``infer`` and ``train`` under
every weight schedule, the weight vectors of every schedule and RTC's guidance weight. The
denoisers are rebuilt here in numpy, independently of Rust.

Agreement criterion: **absolute** difference at most 1e-6 on every value (the values are of
order 1); the largest difference found is printed per method (and per probe, schedule set and
guidance weight).

Also: the weight schedules against the worked examples of docs/design.md §2 and of the Rust
unit tests, the train prefix mask and training inputs, the sampler's errors, and
:func:`respond` on requests.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import unittest
from pathlib import Path
from typing import Any, Optional

import numpy as np

from seam_client import Chunk, InferenceRequest, Method, Request
from seam_client import methods as M
from seam_client.methods import SampleError

GOLDEN = Path(__file__).resolve().parent / ".." / ".." / "policy" / "tests" / "golden" / "methods.json"
TOL = 1e-6
"""Largest absolute difference allowed between Python and Rust."""
LAMBDA_FLOOR = 1e-12
"""The mixture's eigenvalue floor (policy/src/mixture.rs)."""


def load_golden() -> dict:
    if not GOLDEN.is_file():
        raise FileNotFoundError(
            f"{GOLDEN} not found (write it with SEAM_WRITE_GOLDEN=1 cargo test -p seam-policy --test golden_methods)"
        )
    with open(GOLDEN) as f:
        return json.load(f)


# -------------------------------------------------------------------------------------------
# The denoisers, rebuilt from their data
# -------------------------------------------------------------------------------------------


class LinearModel:
    """``v(x, τ) = (A₀ + τA₁)x + b₀ + τb₁`` over the flattened chunk."""

    def __init__(self, d: dict) -> None:
        n = d["dim"]
        self.a0 = np.asarray(d["A0"], float).reshape(n, n)
        self.a1 = np.asarray(d["A1"], float).reshape(n, n)
        self.b0 = np.asarray(d["b0"], float)
        self.b1 = np.asarray(d["b1"], float)

    def velocity(self, x: np.ndarray, tau: float) -> np.ndarray:
        xf = np.asarray(x, float).reshape(-1)
        v = (self.a0 + tau * self.a1) @ xf + (self.b0 + tau * self.b1)
        return v.reshape(np.shape(x))

    def vjp(self, x: np.ndarray, tau: float, c: np.ndarray) -> np.ndarray:
        cf = np.asarray(c, float).reshape(-1)
        g = cf + (1.0 - tau) * ((self.a0 + tau * self.a1).T @ cf)
        return g.reshape(np.shape(x))


class Block:
    """One DoF's temporal covariance, diagonalised (eigenvalues floored as in Rust)."""

    def __init__(self, cov: np.ndarray) -> None:
        self.cov = 0.5 * (cov + cov.T)
        lam, q = np.linalg.eigh(self.cov)
        self.lam = np.maximum(lam, LAMBDA_FLOOR)
        self.q = q


class MixtureModel:
    """The exact flow-matching model of a Gaussian mixture over ``frames × dof`` chunks with
    independent DoFs (docs/design.md §6): per component ``x_τ ~ N(τμ, C)``,
    ``C = τ²Σ + (1 − τ)²I``, ``v = μ + (τΣ − (1 − τ)I)C⁻¹(x − τμ)``, weighted by the
    responsibilities; ``x̂₁``'s vector–Jacobian product with the responsibility terms."""

    def __init__(self, frames: int, dof: int, log_weights: np.ndarray, means: list, blocks: list) -> None:
        self.frames, self.dof = frames, dof
        lw = np.asarray(log_weights, float)
        self.log_weights = lw - (lw.max() + np.log(np.exp(lw - lw.max()).sum()))
        self.means = means  # per component: (frames, dof)
        self.blocks = blocks  # per component: list of Block per DoF

    @classmethod
    def from_json(cls, d: dict) -> "MixtureModel":
        frames, dof = d["frames"], d["dof"]
        comps = d["components"]
        return cls(
            frames,
            dof,
            np.log([c["weight"] for c in comps]),
            [np.asarray(c["mean"], float).reshape(frames, dof) for c in comps],
            [[Block(np.asarray(m, float).reshape(frames, frames)) for m in c["cov"]] for c in comps],
        )

    def _posterior(self, x: np.ndarray, tau: float):
        x = np.asarray(x, float).reshape(self.frames, self.dof)
        one_m = 1.0 - tau
        logl, zs, cs = [], [], []
        for lw, mu, blks in zip(self.log_weights, self.means, self.blocks):
            acc = 0.0
            zk, ck = [], []
            for d, blk in enumerate(blks):
                z = blk.q.T @ (x[:, d] - tau * mu[:, d])
                c = tau * tau * blk.lam + one_m * one_m
                acc += np.sum(np.log(c) + z * z / c)
                zk.append(z)
                ck.append(c)
            logl.append(lw - 0.5 * acc)
            zs.append(zk)
            cs.append(ck)
        logl = np.asarray(logl)
        resp = np.exp(logl - logl.max())
        return resp / resp.sum(), zs, cs

    def velocity(self, x: np.ndarray, tau: float) -> np.ndarray:
        resp, zs, cs = self._posterior(x, tau)
        one_m = 1.0 - tau
        v = np.zeros((self.frames, self.dof))
        for r, mu, blks, zk, ck in zip(resp, self.means, self.blocks, zs, cs):
            for d, blk in enumerate(blks):
                v[:, d] += r * (mu[:, d] + blk.q @ (zk[d] * (tau * blk.lam - one_m) / ck[d]))
        return v.reshape(np.shape(x))

    def vjp(self, x: np.ndarray, tau: float, e: np.ndarray) -> np.ndarray:
        """``g = Σₖ rₖAₖe − Σₖ rₖ(eᵀmₖ − Σⱼ rⱼeᵀmⱼ)·bₖ``, ``Aₖ = τΣₖCₖ⁻¹``, ``bₖ = Cₖ⁻¹(x − τμₖ)``."""
        resp, zs, cs = self._posterior(x, tau)
        e2 = np.asarray(e, float).reshape(self.frames, self.dof)
        em, ae, bs = [], [], []
        for mu, blks, zk, ck in zip(self.means, self.blocks, zs, cs):
            emk = 0.0
            aek, bk = [], []
            for d, blk in enumerate(blks):
                qe = blk.q.T @ e2[:, d]
                m = mu[:, d] + blk.q @ (tau * blk.lam / ck[d] * zk[d])
                emk += e2[:, d] @ m
                aek.append(blk.q @ (tau * blk.lam / ck[d] * qe))
                bk.append(blk.q @ (zk[d] / ck[d]))
            em.append(emk)
            ae.append(aek)
            bs.append(bk)
        em_bar = float(np.dot(resp, em))
        g = np.zeros((self.frames, self.dof))
        for r, emk, aek, bk in zip(resp, em, ae, bs):
            for d in range(self.dof):
                g[:, d] += r * aek[d] - r * (emk - em_bar) * bk[d]
        return g.reshape(np.shape(x))

    def condition_on_prefix(self, prefix: np.ndarray, p: int) -> "MixtureModel":
        """The mixture over frames ``[p, frames)`` given frames ``[0, p)`` = ``prefix``: each
        component conditioned exactly (per DoF), reweighted by the prefix's likelihood."""
        if p == 0:
            return self
        y = np.asarray(prefix, float).reshape(-1)[: p * self.dof].reshape(p, self.dof)
        lws, means, blocks = [], [], []
        for lw, mu, blks in zip(self.log_weights, self.means, self.blocks):
            loglik = 0.0
            mean = np.zeros((self.frames - p, self.dof))
            bl = []
            for d, blk in enumerate(blks):
                s = blk.cov
                saa, sab, sbb = s[:p, :p], s[:p, p:], s[p:, p:]
                diff = y[:, d] - mu[:p, d]
                alpha = np.linalg.solve(saa, diff)
                mean[:, d] = mu[p:, d] + sab.T @ alpha
                cond = sbb - sab.T @ np.linalg.solve(saa, sab)
                bl.append(Block(0.5 * (cond + cond.T)))
                _, logdet = np.linalg.slogdet(saa)
                loglik += -0.5 * (diff @ alpha + logdet)
            lws.append(lw + loglik)
            means.append(mean)
            blocks.append(bl)
        return MixtureModel(self.frames - p, self.dof, np.asarray(lws), means, blocks)


class PrefixConditioned:
    """A perfectly trained prefix-conditioned model built from a mixture: it reads the
    conditioned frames from the per-frame flow time (1 on the prefix, ``sample(...,
    per_frame_tau=True)``) and their values from ``x``, and returns the conditioned mixture's
    velocity on the other frames (0 on the prefix, which the sampler ignores)."""

    def __init__(self, mixture: MixtureModel) -> None:
        self.mixture = mixture
        self.calls = 0

    def velocity(self, x: np.ndarray, times: np.ndarray) -> np.ndarray:
        self.calls += 1
        times = np.asarray(times, float)
        assert times.shape == (self.mixture.frames,), times.shape
        p = int(np.sum(times == 1.0))
        assert np.all(times[:p] == 1.0) and np.all(times[p:] < 1.0)
        x2 = np.asarray(x, float).reshape(self.mixture.frames, self.mixture.dof)
        v = np.zeros_like(x2)
        if p < self.mixture.frames:
            cond = self.mixture.condition_on_prefix(x2[:p], p)
            v[p:] = cond.velocity(x2[p:], float(times[p]))
        return v.reshape(np.shape(x))


class NoiseFrom:
    """An ``rng`` for :func:`respond` that returns fixed noise."""

    def __init__(self, noise: Any) -> None:
        self.noise = np.asarray(noise, float)

    def standard_normal(self, shape: Any) -> np.ndarray:
        return self.noise.reshape(shape).copy()


def max_abs(a: Any, b: Any) -> float:
    a = np.asarray(a, float).reshape(-1)
    b = np.asarray(b, float).reshape(-1)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.max(np.abs(a - b))) if a.size else 0.0


WIRE_METHOD = {"none": Method.Async, "simple": Method.Simple, "infer": Method.Infer, "train": Method.Train}


# -------------------------------------------------------------------------------------------
# Against the Rust golden file
# -------------------------------------------------------------------------------------------


class GoldenTest(unittest.TestCase):
    golden: dict
    linear: LinearModel
    mixture: MixtureModel

    @classmethod
    def setUpClass(cls) -> None:
        cls.golden = load_golden()
        cls.linear = LinearModel(cls.golden["models"]["linear"])
        cls.mixture = MixtureModel.from_json(cls.golden["models"]["mixture"])

    def model(self, name: str) -> Any:
        return self.linear if name == "linear" else self.mixture

    def run_case(self, c: dict, trace: Optional[list] = None) -> np.ndarray:
        h, dof = c["h"], c["dof"]
        x0 = np.asarray(c["noise"], float).reshape(h, dof)
        plan = np.asarray(c["plan"], float).reshape(-1, dof)
        if c["method"] == "train":
            model = PrefixConditioned(self.mixture)
            return M.sample(
                model.velocity, x0, c["steps"], "train", plan, c["weights"],
                d_est=c["d_est"], per_frame_tau=True, trace=trace,
            )
        m = self.model(c["model"])
        return M.sample(
            m.velocity, x0, c["steps"], c["method"], plan, c["weights"],
            vjp=m.vjp, beta=c["beta"], trace=trace,
        )

    def test_models_rebuilt_from_the_file(self) -> None:
        worst: dict[str, float] = {}
        for pr in self.golden["probes"]:
            x = np.asarray(pr["x"], float)
            if pr["prefix_frames"]:
                p = pr["prefix_frames"]
                cond = self.mixture.condition_on_prefix(np.asarray(pr["prefix"], float), p)
                d = max_abs(cond.velocity(x, pr["tau"]), pr["v"])
                key = "mixture conditioned velocity"
            else:
                m = self.model(pr["model"])
                d = max(max_abs(m.velocity(x, pr["tau"]), pr["v"]), max_abs(m.vjp(x, pr["tau"], np.asarray(pr["e"])), pr["vjp"]))
                key = f"{pr['model']} velocity and vjp"
            worst[key] = max(worst.get(key, 0.0), d)
            self.assertLessEqual(d, TOL, f"{key} at tau {pr['tau']}")
        for k, d in sorted(worst.items()):
            print(f"\n  probe {k}: largest |python - rust| {d:.3e}", end="")

    def test_weights_of_every_schedule(self) -> None:
        worst = 0.0
        seen = set()
        for row in self.golden["weights"]:
            got = M.weights(row["schedule"], row["h"], row["s"], row["d_est"], row["end"])
            d = max_abs(got, row["weights"])
            worst = max(worst, d)
            seen.add(row["schedule"])
            self.assertLessEqual(d, TOL, row)
        self.assertEqual(seen, set(M.SCHEDULES))
        print(f"\n  weights ({len(self.golden['weights'])} vectors): largest |python - rust| {worst:.3e}", end="")

    def test_guidance_weight(self) -> None:
        worst = 0.0
        for row in self.golden["guidance_weight"]:
            d = abs(M.guidance_weight(row["tau"], row["beta"]) - row["r"])
            worst = max(worst, d)
            self.assertLessEqual(d, TOL, row)
        print(f"\n  guidance weight: largest |python - rust| {worst:.3e}", end="")

    def test_every_method_and_schedule(self) -> None:
        worst: dict[str, float] = {}
        by_model: dict[str, float] = {}
        covered: dict[str, set] = {}
        caps = {"beta": 0, "rtc": 0, "n_alpha": 0}
        for c in self.golden["cases"]:
            trace: list = []
            got = self.run_case(c, trace)
            d = max_abs(got, c["output"])
            worst[c["method"]] = max(worst.get(c["method"], 0.0), d)
            key = f"{c['model']}/{c['method']}"
            by_model[key] = max(by_model.get(key, 0.0), d)
            covered.setdefault(c["method"], set()).add(c["schedule"])
            self.assertLessEqual(d, TOL, c["name"])
            for st in trace:
                if "r" in st:
                    if st["r"] == st["n_alpha"] and st["n_alpha"] < st["rtc"]:
                        caps["n_alpha"] += 1
                    elif st["rtc"] == c["beta"]:
                        caps["beta"] += 1
                    else:
                        caps["rtc"] += 1
        self.assertEqual(set(worst), set(M.METHODS))
        self.assertEqual(covered["simple"], set(M.SCHEDULES))
        self.assertEqual(covered["infer"], set(M.SCHEDULES))
        # Every branch of r = min(β, RTC's weight, N·α) was taken by some step.
        self.assertTrue(all(n > 0 for n in caps.values()), caps)
        for k in M.METHODS:
            print(f"\n  {k}: largest |python - rust| {worst[k]:.3e}", end="")
        for k, d in sorted(by_model.items()):
            print(f"\n    {k}: {d:.3e}", end="")
        print(f"\n  infer steps by the term of r that bound: {caps}", end="")

    def test_respond_on_the_golden_requests(self) -> None:
        """The same cases as wire requests (float32 plan and weights, exact in the file)."""
        worst: dict[str, float] = {}
        for c in self.golden["cases"]:
            h, dof = c["h"], c["dof"]
            plan32 = np.asarray(c["plan"], np.float32)
            w32 = np.asarray(c["weights"], np.float32)
            self.assertTrue(np.array_equal(plan32.astype(float), c["plan"]), "plan not f32-exact")
            self.assertTrue(np.array_equal(w32.astype(float), c["weights"]), "weights not f32-exact")
            msg = InferenceRequest(7, 1_000_000, c["d_est"], c["s"], h, WIRE_METHOD[c["method"]], np.zeros(dof), plan32, w32)
            if c["method"] == "train":
                model = PrefixConditioned(self.mixture)
                frames = M.respond(msg, lambda x, t, obs: model.velocity(x, t), c["steps"], NoiseFrom(c["noise"]), per_frame_tau=True)
            else:
                m = self.model(c["model"])
                frames = M.respond(
                    msg, lambda x, t, obs: m.velocity(x, t), c["steps"], NoiseFrom(c["noise"]),
                    vjp=lambda x, t, obs, e: m.vjp(x, t, e), beta=c["beta"],
                )
            self.assertEqual(frames.shape, (h, dof))
            d = max_abs(frames, c["output"])
            worst[c["method"]] = max(worst.get(c["method"], 0.0), d)
            self.assertLessEqual(d, TOL, c["name"])
            if c["method"] == "train":
                p = M.train_prefix_frames(c["d_est"], len(c["plan"]) // dof, h)
                # The delay region is the plan, bit for bit.
                self.assertTrue(np.array_equal(frames[:p], plan32.reshape(-1, dof)[:p].astype(float)))
        for k in M.METHODS:
            print(f"\n  respond {k}: largest |python - rust| {worst[k]:.3e}", end="")


# -------------------------------------------------------------------------------------------
# Unit tests
# -------------------------------------------------------------------------------------------


def close(a: Any, b: Any, tol: float = 1e-12) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) < tol))


class WeightsTest(unittest.TestCase):
    def test_worked_example(self) -> None:
        # docs/design.md §2: linear, start 2, end 6, H 10.
        self.assertTrue(close(M.weights("linear", 10, 4, 2), [1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0]))

    def test_ones_step_exp(self) -> None:
        self.assertTrue(close(M.weights("ones", 6, 2, 1), [1, 1, 1, 1, 0, 0]))
        self.assertTrue(close(M.weights("step", 6, 2, 2), [1, 1, 0, 0, 0, 0]))
        lin = M.weights("linear", 24, 4, 8)
        exp = M.weights("exp", 24, 4, 8)
        self.assertTrue(close(exp, lin * (np.exp(lin) - 1) / (math.e - 1)))

    def test_paper_defaults(self) -> None:
        w = M.weights("linear", 24, 4, 8)
        self.assertTrue(np.all(w[:8] == 1.0))
        self.assertAlmostEqual(w[8], 12 / 13, places=12)
        self.assertAlmostEqual(w[19], 1 / 13, places=12)
        self.assertTrue(np.all(w[20:] == 0.0))
        self.assertEqual(int(np.sum(M.weights("step", 24, 4, 8) == 1.0)), 8)
        self.assertTrue(close(M.weights("linear", 6, 2, 0), [0.8, 0.6, 0.4, 0.2, 0, 0]))

    def test_start_clamped_to_end(self) -> None:
        self.assertTrue(close(M.weights("step", 6, 2, 9), [1, 1, 1, 1, 0, 0]))
        self.assertTrue(close(M.weights("linear", 6, 2, 9), [1, 1, 1, 1, 0, 0]))

    def test_a_short_plan_ends_the_ramp(self) -> None:
        short = M.weights("linear", 24, 4, 8, end=12)
        self.assertTrue(close(short[:8], [1] * 8))
        self.assertTrue(close(short[8:13], [0.8, 0.6, 0.4, 0.2, 0.0]))
        self.assertTrue(np.all(short[12:] == 0.0))
        full = M.weights("linear", 24, 4, 8)
        self.assertTrue(np.array_equal(M.weights("linear", 24, 4, 8, end=20), full))
        self.assertTrue(np.array_equal(M.weights("linear", 24, 4, 8, end=24), full))
        self.assertTrue(np.array_equal(M.weights("linear", 24, 4, 8, end=8), M.weights("step", 24, 16, 8)))

    def test_every_weight_within_0_and_1(self) -> None:
        for sc in M.SCHEDULES:
            for h in range(1, 17):
                for s in range(1, h + 1):
                    for d in range(0, h + 1):
                        w = M.weights(sc, h, s, d)
                        self.assertTrue(np.all((w >= 0) & (w <= 1)), (sc, h, s, d))
                        self.assertTrue(np.all(w[h - s:] == 0.0))

    def test_names(self) -> None:
        self.assertEqual(M.default_schedule("infer"), "exp")
        self.assertEqual(M.default_schedule(Method.Train), "step")
        self.assertEqual(M.default_schedule("simple"), "linear")
        self.assertEqual(M.method_name(Method.AsyncBlend), "none")
        self.assertEqual(M.method_name("async-blend"), "none")
        self.assertEqual(M.method_name(4), "infer")
        with self.assertRaises(SampleError):
            M.weights("cosine", 4, 1, 1)
        with self.assertRaises(SampleError):
            M.method_name("blend")

    def test_guidance_weight_values(self) -> None:
        # As policy/src/sampler.rs's unit test.
        self.assertEqual(M.guidance_weight(0.0, 5.0), 5.0)
        self.assertEqual(M.guidance_weight(1.0, 5.0), 5.0)
        self.assertEqual(M.guidance_weight(float("nan"), 5.0), 5.0)
        self.assertAlmostEqual(M.guidance_weight(0.5, 5.0), 2.0, places=12)
        self.assertAlmostEqual(M.guidance_weight(0.25, 5.0), 10 / 3, places=12)
        self.assertAlmostEqual(M.guidance_weight(0.25, 3.0), 3.0, places=12)
        self.assertEqual(M.guidance_weight(0.5, 0.0), 0.0)
        self.assertEqual(M.guidance_weight(1e-300, 5.0), 5.0)
        self.assertEqual(M.optimal_step([0.0], [0.0], [1.0]), math.inf)
        self.assertEqual(M.optimal_step([1.0, 2.0], [1.0, 1.0], [1.0, 0.0]), 5.0)


class TrainTest(unittest.TestCase):
    def test_prefix_mask(self) -> None:
        self.assertEqual(M.prefix_mask(8, 3).tolist(), [True] * 3 + [False] * 5)
        self.assertEqual(M.prefix_mask(8, 0).tolist(), [False] * 8)
        self.assertEqual(M.prefix_mask(4, 9).tolist(), [True] * 4)
        batch = M.prefix_mask(5, np.array([0, 2, 5]))
        self.assertEqual(batch.shape, (3, 5))
        self.assertEqual(batch.sum(axis=1).tolist(), [0, 2, 5])
        # With s, the mask is the step schedule.
        for h in range(1, 12):
            for s in range(1, h + 1):
                for d in range(0, h + 2):
                    self.assertTrue(np.array_equal(M.prefix_mask(h, d, s).astype(float), M.weights("step", h, s, d)))
        with self.assertRaises(SampleError):
            M.prefix_mask(4, -1)
        with self.assertRaises(SampleError):
            M.prefix_mask(4, 1.5)

    def test_prefix_frames_of_a_request(self) -> None:
        self.assertEqual(M.train_prefix_frames(8, 20, 24), 8)
        self.assertEqual(M.train_prefix_frames(8, 5, 24), 5)
        self.assertEqual(M.train_prefix_frames(0, 20, 24), 0)
        self.assertEqual(M.frame_times(4, 2, 0.25).tolist(), [1.0, 1.0, 0.25, 0.25])

    def test_sample_delay(self) -> None:
        rng = np.random.default_rng(3)
        d = M.sample_delay(rng, 6, d_min=1, size=5000)
        self.assertEqual((int(d.min()), int(d.max())), (1, 6))
        self.assertTrue(np.all(np.abs(np.bincount(d, minlength=7)[1:] / 5000 - 1 / 6) < 0.03))
        p = M.sample_delay(np.random.default_rng(4), 3, probs=[0, 0, 1, 0], size=10)
        self.assertTrue(np.all(p == 2))
        self.assertIsInstance(M.sample_delay(5, 4), int)
        self.assertEqual(M.sample_delay(9, 10, size=20).tolist(), M.sample_delay(9, 10, size=20).tolist())
        with self.assertRaises(SampleError):
            M.sample_delay(rng, 2, probs=[1.0])
        with self.assertRaises(SampleError):
            M.sample_delay(rng, 1, d_min=2)

    def test_train_inputs(self) -> None:
        rng = np.random.default_rng(0)
        x1 = rng.standard_normal((3, 6, 2))
        eps = rng.standard_normal((3, 6, 2))
        tau = np.array([0.1, 0.5, 0.9])
        delay = np.array([0, 2, 4])
        b = M.train_inputs(x1, eps, tau, delay)
        for k in range(3):
            d = delay[k]
            self.assertTrue(np.array_equal(b.x_tau[k, :d], x1[k, :d]))
            self.assertTrue(np.allclose(b.x_tau[k, d:], tau[k] * x1[k, d:] + (1 - tau[k]) * eps[k, d:]))
            self.assertEqual(b.tau_frames[k].tolist(), [1.0] * d + [tau[k]] * (6 - d))
            self.assertEqual(b.loss_mask[k].tolist(), [0.0] * d + [1.0] * (6 - d))
        self.assertTrue(np.array_equal(b.target, x1 - eps))
        # The same at inference: frame_times of the prefix, what sample(..., per_frame_tau) feeds.
        self.assertTrue(np.array_equal(b.tau_frames[1], M.frame_times(6, 2, 0.5)))
        single = M.train_inputs(x1[0], eps[0], 0.3, 2, s=2)
        self.assertEqual(single.x_tau.shape, (6, 2))
        self.assertEqual(single.prefix.tolist(), [True, True, False, False, False, False])

    def test_sample_train_keeps_the_plan(self) -> None:
        target = np.arange(12, dtype=float).reshape(6, 2)
        seen = []

        def velocity(x: np.ndarray, tau: float) -> np.ndarray:
            seen.append(x[:3].copy())
            return (target - x) / (1.0 - tau) + 1e3 * np.eye(6, 2)  # garbage on the prefix too

        plan = np.full((4, 2), 0.1, np.float32).astype(float)
        x0 = np.random.default_rng(1).standard_normal((6, 2))
        out = M.sample(velocity, x0, 5, "train", plan, [1, 1, 1, 0, 0, 0], d_est=3)
        self.assertTrue(np.array_equal(out[:3], plan[:3]))
        self.assertTrue(all(np.array_equal(s, plan[:3]) for s in seen))
        self.assertTrue(np.allclose(out[3:], target[3:]))
        with self.assertRaises(SampleError):
            M.sample(velocity, x0, 5, "train", plan)  # no d_est


class SampleTest(unittest.TestCase):
    @staticmethod
    def point_mass(target: np.ndarray):
        return lambda x, tau: (target - x) / (1.0 - tau)

    def test_euler_reaches_point_mass(self) -> None:
        t = np.array([1.0, -2.0, 0.5, 3.0])
        x = M.sample(self.point_mass(t), np.random.default_rng(3).standard_normal(4), 7)
        self.assertTrue(close(x, t))

    def test_simple_full_weight_lands_on_plan(self) -> None:
        t = np.array([[1.0, -2.0], [0.5, 3.0]])
        x = M.sample(self.point_mass(t), np.random.default_rng(11).standard_normal((2, 2)), 5, "simple", [[7.0, 8.0]], [1.0, 0.0])
        self.assertTrue(close(x, [[7.0, 8.0], [0.5, 3.0]], 1e-9))

    def test_errors(self) -> None:
        m = self.point_mass(np.zeros(4))
        x0 = np.zeros(4)
        with self.assertRaises(SampleError) as e:
            M.sample(m, x0, 0)
        self.assertEqual(e.exception.kind, "no_steps")
        with self.assertRaises(SampleError) as e:
            M.sample(m, x0, 2, "simple", [1.0, 1.0, 1.0], [1.0], dof=2)
        self.assertEqual(e.exception.kind, "prior_shape")
        with self.assertRaises(SampleError) as e:
            M.sample(m, x0, 2, "infer", [1.0, 1.0], [1.0], dof=2)
        self.assertEqual(e.exception.kind, "vjp_unsupported")
        with self.assertRaises(SampleError) as e:
            M.sample(m, x0, 2, "infer", [1.0, 1.0], [1.0], dof=2, beta=float("nan"))
        self.assertEqual(e.exception.kind, "beta")
        with self.assertRaises(SampleError) as e:
            M.sample(lambda x, t: np.zeros(3), x0, 2)
        self.assertEqual(e.exception.kind, "shape")
        with self.assertRaises(SampleError) as e:
            M.sample(lambda x, t: np.full(4, np.inf), x0, 2)
        self.assertEqual(e.exception.kind, "non_finite")
        self.assertTrue(issubclass(SampleError, ValueError))

    def test_jvp_replaces_the_second_vjp(self) -> None:
        calls = {"vjp": 0, "jvp": 0}

        def vjp(x, t, c):
            calls["vjp"] += 1
            return c

        def jvp(x, t, c):
            calls["jvp"] += 1
            return c

        M.sample(lambda x, t: -x, np.ones((3, 1)), 4, "infer", [[0.0]], [1.0, 0, 0], vjp=vjp, jvp=jvp)
        self.assertEqual(calls, {"vjp": 4, "jvp": 4})
        calls.update(vjp=0, jvp=0)
        M.sample(lambda x, t: -x, np.ones((3, 1)), 4, "infer", [[0.0]], [1.0, 0, 0], vjp=vjp)
        self.assertEqual(calls, {"vjp": 8, "jvp": 0})


class RespondTest(unittest.TestCase):
    """respond() on requests with a point-mass denoiser: x̂₁ = target for every x_τ."""

    H, DOF = 6, 2
    TARGET = np.linspace(-1, 1, 12).reshape(6, 2)

    def request(self, method: Method, plan_frames: int = 4, d_est: int = 2) -> InferenceRequest:
        plan = np.full((plan_frames, self.DOF), 0.75, np.float32)
        w = M.weights(M.default_schedule(method), self.H, 2, d_est, end=plan_frames or None) if plan_frames else np.zeros(0)
        return InferenceRequest(3, 5_000_000, d_est, 2, self.H, method, np.array([0.1, -0.1]), plan, w)

    def denoiser(self, x: np.ndarray, t: Any, obs: Any) -> np.ndarray:
        self.obs = obs
        one_m = 1.0 - np.asarray(t, float)
        if one_m.ndim:  # per-frame times (train): 0 on the prefix, whose velocity is ignored
            one_m = np.where(one_m == 0.0, 1.0, one_m).reshape(-1, 1)
        return (self.TARGET - x) / one_m

    def vjp(self, x: np.ndarray, t: float, obs: Any, c: np.ndarray) -> np.ndarray:
        return np.zeros_like(c)  # x̂₁ does not depend on x_τ

    def test_methods(self) -> None:
        plain = M.respond(self.request(Method.Sync), self.denoiser, 5, 0)
        self.assertEqual(plain.shape, (self.H, self.DOF))
        self.assertTrue(close(plain, self.TARGET, 1e-9))
        simple = M.respond(self.request(Method.Simple), self.denoiser, 5, 1)
        # Weight 1 on frames [0, 2): the plan; 0 from frame 4 (the plan's end): the model.
        self.assertTrue(close(simple[:2], np.full((2, 2), 0.75), 1e-9))
        self.assertTrue(close(simple[4:], self.TARGET[4:], 1e-9))
        train = M.respond(self.request(Method.Train), self.denoiser, 5, 2, per_frame_tau=True)
        self.assertTrue(np.array_equal(train[:2], np.full((2, 2), 0.75)))
        self.assertTrue(close(train[2:], self.TARGET[2:], 1e-9))
        # A Jacobian of 0: no guidance, the model's chunk.
        infer = M.respond(self.request(Method.Infer), self.denoiser, 5, 3, vjp=self.vjp)
        self.assertTrue(close(infer, self.TARGET, 1e-9))
        self.assertIsInstance(self.obs, InferenceRequest)
        chunk = Chunk.from_frames(3, 5_000_000, simple)
        self.assertEqual((chunk.h, chunk.dof), (self.H, self.DOF))

    def test_client_request_and_obs(self) -> None:
        req = Request.from_message(self.request(Method.Simple), 0, None)
        out = M.respond(req, self.denoiser, 4, np.random.default_rng(0), obs="camera")
        self.assertEqual(self.obs, "camera")
        self.assertTrue(close(out[:2], np.full((2, 2), 0.75), 1e-9))
        # The same noise gives the same chunk.
        again = M.respond(req, self.denoiser, 4, np.random.default_rng(0), obs="camera")
        self.assertTrue(np.array_equal(out, again))

    def test_refusals(self) -> None:
        with self.assertRaises(SampleError) as e:
            M.respond(self.request(Method.Infer), self.denoiser, 5, 0)
        self.assertEqual(e.exception.kind, "vjp_unsupported")
        bad = self.request(Method.Simple)
        bad.weights = np.array([1.5] * self.H, np.float32)
        with self.assertRaises(SampleError) as e:
            M.respond(bad, self.denoiser, 5, 0)
        self.assertEqual(e.exception.kind, "request")
        short = self.request(Method.Simple)
        short.weights = np.ones(3, np.float32)
        with self.assertRaises(SampleError):
            M.respond(short, self.denoiser, 5, 0)
        ragged = self.request(Method.Simple)
        ragged.plan = np.ones(3, np.float32)
        with self.assertRaises(SampleError):
            M.respond(ragged, self.denoiser, 5, 0)


class DivergenceTest(unittest.TestCase):
    """``respond_checked``: a plan far from the model's own prediction is dropped and the
    chunk marked; one on it is followed."""

    @staticmethod
    def toward(goal: float):
        # A model whose data is the constant chunk `goal`: v = (goal − x)/(1 − τ).
        return lambda x, t, obs: (goal - np.asarray(x)) / (1.0 - t)

    def request(self, plan_value: float) -> Request:
        h, dof = 6, 2
        return Request(
            request_id=1, t_obs_us=0, d_est=2, s=1, h=h, method=Method.Train,
            state=np.zeros(dof, np.float32), plan=np.full((4, dof), plan_value, np.float32),
            weights=M.weights("step", h, 1, 2, end=4).astype(np.float32),
            received_local_us=0, received_controller_us=None,
        )

    def test_a_far_plan_is_dropped_and_marked(self) -> None:
        model = self.toward(0.0)
        far, diverged = M.respond_checked(self.request(3.0), model, 8, 1, threshold=1.0)
        self.assertTrue(diverged)
        self.assertLess(float(np.max(np.abs(far))), 1e-9)  # the model's own chunk, not the plan
        near, diverged = M.respond_checked(self.request(0.2), model, 8, 1, threshold=1.0)
        self.assertFalse(diverged)
        np.testing.assert_allclose(near[:2], 0.2, atol=1e-6)  # train imposes the plan
        self.assertAlmostEqual(M.delay_region_distance(np.full((4, 2), 3.0), 2, far, 2), 3.0)

    def test_the_flag_travels_in_the_chunk(self) -> None:
        c = Chunk.from_frames(7, 100, np.zeros((2, 3)), diverged=True)
        self.assertTrue(c.diverged)
        self.assertEqual(c.flags, Chunk.DIVERGED)
        with self.assertRaises(ValueError):
            Chunk(7, 100, 3, 2, np.zeros(6), 0x02)


class TorchTest(unittest.TestCase):
    def test_methods_does_not_import_torch(self) -> None:
        code = "import sys, seam_client.methods; print('torch' in sys.modules)"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ), check=True)
        self.assertEqual(out.stdout.strip(), "False")

    def test_denoised_vjp(self) -> None:
        a = np.array([[0.5, 0.2], [-0.3, 0.1]])
        vjp = M.denoised_vjp(lambda x, tau, c: a.T @ c)
        c = np.array([1.0, -2.0])
        self.assertTrue(close(vjp(np.zeros(2), 0.25, c), c + 0.75 * a.T @ c))

    def test_torch_vjp(self) -> None:
        try:
            import torch
        except ImportError:
            self.skipTest("torch not installed (optional)")
        golden = load_golden()
        lin = LinearModel(golden["models"]["linear"])
        a0, a1 = torch.tensor(lin.a0), torch.tensor(lin.a1)
        b0, b1 = torch.tensor(lin.b0), torch.tensor(lin.b1)

        def v(x, tau):
            return (a0 + tau * a1) @ x + b0 + tau * b1

        vjp = M.torch_vjp(v, dtype=torch.float64)
        vel = M.torch_velocity(v, dtype=torch.float64)
        x = np.random.default_rng(0).standard_normal(lin.b0.size)
        c = np.random.default_rng(1).standard_normal(lin.b0.size)
        self.assertTrue(close(vjp(x, 0.3, c), lin.vjp(x, 0.3, c), 1e-12))
        self.assertTrue(close(vel(x, 0.3), lin.velocity(x, 0.3), 1e-12))


if __name__ == "__main__":
    unittest.main()
