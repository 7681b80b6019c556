"""The encoder-resolution report (paper (10), made exact): for each formula, the least
encoder resolution R such that n_sigma sigma of the wheel-torque estimate stays below
the detection signal S, and the figure of the torque noise against R (theory lines,
Monte-Carlo points).  What ``cio encoder`` prints and draws (docs/quantization.md).

Call these with float64 enabled (``with jax.enable_x64(True):``), like every function
of this package.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from cio_jax.errors import ConfigError
from cio_jax.files import save_figure
from cio_jax.quantization._design import noise_sensitivity
from cio_jax.quantization._montecarlo import counts_per_sample, monte_carlo, smooth_motion, white_motion
from cio_jax.quantization._rule import integer_bits, required_bits, torque_noise_gain, torque_noise_std
from cio_jax.quantization._theory import (
    FORMULAS,
    cascade_ratio,
    derivative_gain,
    quantization_step,
    quantization_variance,
    stage_time_constants,
)

# The largest resolution the report offers to buy [bit].
MAX_BITS = 64

LABELS = {
    "direct": {
        "exact": "exact (Lyapunov, 2-state cascade)",
        "paper27": "paper (27) (first stage treated as white)",
        "paper10": "paper (10) as printed",
    },
    "momentum": {
        "exact": "exact (Lyapunov, pseudo-diff. -> observer (5c))",
        "paper27": "paper's method (stages treated as white)",
        "paper10": "paper (10) as printed (direct estimator only)",
    },
}


@dataclasses.dataclass(frozen=True)
class EncoderReport:
    """The encoder-resolution rule for one set of inputs.

    ``inputs``: ts, tau, signal, inertia, estimator, gain (None for ``direct``),
    n_sigma, form.  ``results``: formula ("exact", "paper27", "paper10") -> a row with
    ``label``, ``bits_real`` (the real-valued R; None where the formula does not apply),
    ``bits`` (the integer R to buy), ``q_max`` [rad], ``q_at_bits`` [rad],
    ``exact_n_sigma_at_bits`` [N m] and, where no resolution is to buy, ``note``.
    ``exact_over_white_variance``: the cascade's exact / white-input variance ratio;
    ``ramp_gain``: the discrete cascade's derivative gain; ``sensitivity``: dR/dtau
    and dR/dT_s of the exact theory [bit/s].
    """

    inputs: dict
    results: dict
    exact_over_white_variance: float
    ramp_gain: float
    sensitivity: dict

    def to_dict(self) -> dict:
        """The report as plain JSON-ready values (the ``cio encoder --json`` shape).

        Returns:
            A dict with the keys inputs, results, exact_over_white_variance,
            ramp_gain and sensitivity.
        """
        return {"inputs": self.inputs, "results": self.results,
                "exact_over_white_variance": self.exact_over_white_variance,
                "ramp_gain": self.ramp_gain, "sensitivity": self.sensitivity}


def encoder_report(ts: float, tau: float, signal: float, inertia: float, *, estimator: str = "direct",
                   gain: float | None = None, n_sigma: float = 3.0, form: str = "paper") -> EncoderReport:
    """The least encoder resolution for wheel-torque detection, by each formula.

    Args:
        ts: sampling period T_s [s].
        tau: pseudo-differentiator time constant tau [s].
        signal: detection signal S [N m]; the rule is n_sigma sigma <= S.
        inertia: wheel spin inertia J [kg m^2].
        estimator: "direct" (J x two pseudo-differentiators) or "momentum"
            (observer (5c) on J w).
        gain: K_we of the momentum observer [1/s] (required for "momentum"; ignored
            for "direct").
        n_sigma: multiple of sigma kept below S (paper (10) hard-codes 3).
        form: discretisation, "paper" ((25b) as printed) or "unit" (unit ramp gain).

    Returns:
        The ``EncoderReport``.

    Raises:
        ConfigError: an input out of range (names it), or a formula that gives a
            non-finite resolution.
    """
    gain = gain if estimator == "momentum" else None
    inputs = {"ts": ts, "tau": tau, "signal": signal, "inertia": inertia, "estimator": estimator,
              "gain": gain, "n_sigma": n_sigma, "form": form}
    results = {}
    for f in FORMULAS:
        if f == "paper10" and n_sigma != 3.0:
            r = None  # (10) hard-codes 3 sigma
        else:
            r = float(required_bits(signal, tau, ts, inertia, estimator, gain, f, n_sigma, form))
            if not math.isfinite(r):
                raise ConfigError(f"the {f} formula gives a non-finite resolution ({r}); "
                                  "the inputs are outside its range", field="signal / tau / ts")
        row = {"label": LABELS[estimator][f], "bits_real": r}
        if r is not None and r < 1:
            # any encoder meets the rule: the real-valued R is no resolution to buy
            row.update(bits=1, q_max=None, q_at_bits=float(quantization_step(1)), exact_n_sigma_at_bits=None,
                       note="any encoder meets the rule (R < 1)")
        elif r is not None and r > MAX_BITS:
            row.update(bits=None, q_max=None, q_at_bits=None, exact_n_sigma_at_bits=None,
                       note=f"no encoder up to {MAX_BITS} bits meets the rule")
        elif r is not None:
            n = int(integer_bits(r))
            sig = float(torque_noise_std(n, tau, ts, inertia, estimator, gain, "exact", form))
            row.update(bits=n, q_max=float(2 * math.pi * 2.0 ** (-r)), q_at_bits=float(quantization_step(n)),
                       exact_n_sigma_at_bits=n_sigma * sig)
        else:
            row.update(bits=None, q_max=None, q_at_bits=None, exact_n_sigma_at_bits=None)
        results[f] = row
    t1, t2 = stage_time_constants(tau, estimator, gain)
    ramp = 1.0 if form == "unit" else float(derivative_gain(t1, ts) * derivative_gain(t2, ts))
    sens = noise_sensitivity(8.0, signal, tau, ts, inertia, estimator, gain, form)
    return EncoderReport(inputs, results, float(cascade_ratio(t1, t2, ts)), ramp,
                         {"dbits_dtau": float(sens.dbits_dtau), "dbits_dts": float(sens.dbits_dts)})


def plot_encoder_noise(report: EncoderReport, path, bits_range: tuple[int, int] = (4, 14), *,
                       mc_speed: float | None = None, mc_episodes: int = 8, mc_steps: int = 3000, seed: int = 0,
                       dpi: int = 120) -> dict:
    """Draw n_sigma sigma of the torque noise against R: the theory of each formula,
    and (with ``mc_speed``) Monte-Carlo points of a wheel whose error is white and of a
    real wheel turning at ``mc_speed``.

    Args:
        report: the report whose inputs are drawn.
        path: the figure file (.png, .pdf, .svg), written atomically.
        bits_range: (MIN, MAX) resolution range [bit].
        mc_speed: wheel rate of the "real wheel" points [rad/s]; None draws the theory
            lines only.
        mc_episodes: Monte-Carlo episodes per point.
        mc_steps: Monte-Carlo samples per episode.
        seed: Monte-Carlo PRNG seed.
        dpi: figure resolution.

    Returns:
        The Monte-Carlo points ({} without them): ``mc_bits``, ``mc_white_n_sigma``,
        ``mc_wheel_n_sigma``, ``mc_wheel_counts_per_sample`` and ``mc_speed``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    i = report.inputs
    ts, tau, J, gain, est, ns, form = (i["ts"], i["tau"], i["inertia"], i["gain"], i["estimator"], i["n_sigma"],
                                       i["form"])
    lo, hi = bits_range
    bits = np.linspace(lo, hi, 200)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for f, style in (("exact", "-"), ("paper27", "--"), ("paper10", ":")):
        s = np.sqrt(np.asarray(torque_noise_gain(tau, ts, J, est, gain, f, form))
                    * np.asarray(quantization_variance(jnp.asarray(bits))))
        ax.semilogy(bits, ns * s, style, label=report.results[f]["label"])
    ax.axhline(i["signal"], color="k", lw=0.8, label=f"S = {i['signal']} N m")
    info = {}
    if mc_speed is not None:
        mc = jax.jit(monte_carlo, static_argnames=("estimator", "n_episodes", "n_steps", "n_burn", "form"))
        rb = jnp.arange(lo, hi + 1, dtype=float)
        t1, t2 = stage_time_constants(tau, est, gain)
        n_burn = int(30 * max(float(t1), float(t2)) / ts) + 10
        key = jax.random.PRNGKey(seed)
        kw = dict(inertia=J, estimator=est, gain=gain, n_episodes=mc_episodes, n_steps=mc_steps, n_burn=n_burn,
                  form=form)
        white = mc(key, rb, tau, ts, white_motion(10.0), **kw)
        c = counts_per_sample(mc_speed, rb, ts)
        real = mc(jax.random.fold_in(key, 1), rb, tau, ts, smooth_motion(c, 0.2, 1.0), **kw)
        sw = ns * np.sqrt(np.asarray(white.torque_var.mean(-1)))
        sr = ns * np.sqrt(np.asarray(real.torque_var.mean(-1)))
        ax.semilogy(np.asarray(rb), sw, "o", mfc="none", label="Monte Carlo, white error")
        ax.semilogy(np.asarray(rb), sr, "x", label=f"Monte Carlo, wheel at {mc_speed:.3g} rad/s (±20 % at 1 Hz)")
        info = {"mc_bits": np.asarray(rb).tolist(), "mc_white_n_sigma": sw.tolist(),
                "mc_wheel_n_sigma": sr.tolist(), "mc_wheel_counts_per_sample": np.asarray(c).tolist(),
                "mc_speed": mc_speed}
    ax.set_xlabel("encoder resolution R [bit]")
    ax.set_ylabel(f"{ns:g} σ of wheel-torque noise [N m]")
    ax.set_title(f"{est}: T_s = {ts} s, τ = {tau} s, J = {J} kg m²", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=dpi)
    return info
