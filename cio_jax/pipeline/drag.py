"""The rotor-drag velocity aid in the evaluation: which samples are free flight, the
per-sample μ input, the INS parameters of the drag model, and the drag-aided
estimators' metrics (docs/ekf.md, "Rotor drag as a velocity aid").

Four estimators are reported: IMU-only (``_imu``), drag-aided (IMU + drag, ``_drag``),
CIO (``_cio``) and CIO + drag (``_cio_drag``).  The first and the third are those of
the evaluation without drag, number for number.

A simulated log gets them only where its simulator applied drag (its generator record's
``settings.drag``).  Free flight, the samples that get the drag update: ``/mode`` = 0 (flying), not in the
pre-mission rest (the alignment's zero-velocity span: on the ground or hovering still),
not within ``DRAG_CONTACT_MARGIN_S`` of a collision input's in-event samples, and, where
the log has rotor speeds, every rotor above a third of its hover speed.  The 5σ
innovation gate of the update catches the rest (an impact the detector missed).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from cio_jax import model
from cio_jax.ekf import DRAG_GATE, DRAG_MODEL_STD, WIND_RW, dilate_mask, drag_body_per_mass, drag_mu_input
from cio_jax.errors import CioError

#: ``drag`` choices of the evaluation: "auto" (still air where the log's vehicle config has
#: a drag model, or ``drag_mu`` is given, and the log has flying samples), "off",
#: "still-air", "wind" (with the two wind states)
DRAG_OPTIONS = ("auto", "off", "still-air", "wind")
#: no drag update within this time of a detected (or true) contact [s]
DRAG_CONTACT_MARGIN_S = 0.2
#: the metrics of ``score`` carried over for the drag-aided estimators
_KEYS = ("vel_rmse", "vel_rmse_final", "vel_rmse_after_collision", "vel_drift_rate", "vel_nees_mean",
         "vel_nees_inside", "ok_fraction", "vel_world_rmse", "tilt_rms_deg")


class DragSetup(NamedTuple):
    """What the drag-aided runs need: ``mode`` ("still-air", or None: not run),
    ``mode`` "wind" with the wind states; ``mu`` (E, T) the μ input (NaN: no update), ``params`` (the ``InsParams`` with the
    vehicle's drag model), ``info`` (what was used, for the metrics) and ``reason``
    (why not run, or "")."""

    mode: str | None
    mu: Any
    params: Any
    info: dict
    reason: str



def drag_setup(log, params, *, drag: str | None = "auto", drag_mu: float | None = None, drag_mu_scale: float = 1.0,
               in_event=None, zupt=None) -> DragSetup:
    """The drag-aided runs' inputs for a log (module doc: the free-flight rule).

    Args:
        log: the FlightLog (``vehicle_toml`` gives k_r and C_d A; ``rotor_speed`` the
            per-sample μ where logged).
        params: the ``InsParams`` of the evaluation.
        drag: one of ``DRAG_OPTIONS`` (None: "auto").
        drag_mu: a μ [1/s] to use at every free-flight sample instead of the vehicle's
            (a fitted coefficient: ``cio sysid drag``), or None.
        drag_mu_scale: a factor on μ (a study of a wrong μ; 1).
        in_event: (E, T) the collision input's in-event flags, or None.
        zupt: (E, T) the pre-mission rest, or None.

    Returns:
        ``DragSetup``.

    Raises:
        CioError: ``field="drag"``, ``"drag_mu"`` or ``"drag_mu_scale"``.
    """
    drag = drag or "auto"
    if drag not in DRAG_OPTIONS:
        raise CioError(f"expected one of {DRAG_OPTIONS}, got {drag!r}", field="drag")
    if drag_mu is not None and not (np.isfinite(drag_mu) and drag_mu > 0):
        raise CioError(f"expected a μ > 0 [1/s], got {drag_mu!r}", field="drag_mu")
    if not (np.isfinite(drag_mu_scale) and drag_mu_scale > 0):
        raise CioError(f"expected a factor > 0, got {drag_mu_scale!r}", field="drag_mu_scale")
    if drag == "off":
        return DragSetup(None, None, params, {}, "off")
    gen = log.generator() if hasattr(log, "generator") else {}
    if isinstance(gen, dict) and gen.get("generator") in ("cio_jax.sim", "cio_jax.navigation") and drag_mu is None \
            and (gen.get("settings") or {}).get("drag") is not True:
        # a simulated log whose simulator applied no drag (SimConfig(drag=False), or older)
        if drag != "auto":
            raise CioError("the log was simulated without aerodynamic drag: no drag to measure", field="drag")
        return DragSetup(None, None, params, {}, "the log was simulated without aerodynamic drag")
    vcfg = log.vehicle() if log.vehicle_toml else None
    n = log.valid_data("rotor_speed") if log.rotor_speed is not None else None
    dt = float(np.median(np.diff(np.asarray(log.time), axis=-1)))
    return drag_setup_arrays(vcfg, params, log.mode, dt, drag=drag, drag_mu=drag_mu, drag_mu_scale=drag_mu_scale,
                             in_event=in_event, zupt=zupt, rotor_speed=n)


def drag_setup_arrays(vcfg, params, mode, dt: float, *, drag: str = "auto", drag_mu: float | None = None,
                      drag_mu_scale: float = 1.0, in_event=None, zupt=None, rotor_speed=None) -> DragSetup:
    """``drag_setup`` from arrays (a sweep's episodes have no FlightLog).

    Args:
        vcfg: the ``VehicleConfig``, or None (unknown: only a given ``drag_mu``).
        params: the ``InsParams``.
        mode: (E, T) 0 flying / 1 rolling.
        dt: the sample time [s].
        drag, drag_mu, drag_mu_scale, in_event, zupt: as ``drag_setup`` (checked there).
        rotor_speed: (E, T, n_rotors) [rev/s] or None (hover μ).

    Returns:
        ``DragSetup``.
    """
    off = lambda why: DragSetup(None, None, params, {}, why)  # noqa: E731
    if drag == "off":
        return off("off")
    if drag_mu is None and (vcfg is None or not vcfg.has_drag):
        why = ("the log has no vehicle config" if vcfg is None else "the vehicle config has no [drag] table")
        if drag != "auto":
            raise CioError(f"{why}: the drag model is unknown (give a fitted μ)", field="drag_mu")
        return off(why)
    free = np.asarray(mode) == 0
    if not free.any():
        if drag != "auto":
            raise CioError("the log has no flying sample (/mode = 0): no drag update to make", field="drag")
        return off("no flying samples")
    if zupt is not None:
        free &= ~np.asarray(zupt, bool)
    if in_event is not None:
        free &= ~dilate_mask(in_event, max(1, int(round(DRAG_CONTACT_MARGIN_S / dt))))
    vp = (vcfg if vcfg is not None else model.default()).params()
    if drag_mu is not None:
        mu = np.where(free, float(drag_mu), np.nan)
        c = drag_body_per_mass(vp) if vcfg is not None and vcfg.has_drag else np.zeros(2)
        source = "given"
    else:
        mu = drag_mu_input(vp, free, rotor_speed)
        c = drag_body_per_mass(vp)
        source = "rotor speeds" if rotor_speed is not None else "hover"
    dtype = np.asarray(params.var_normal).dtype
    f = lambda v: np.asarray(v, dtype)  # noqa: E731
    # the thrust axis's share of the x, y specific force (the vehicle's [drag] thrust_axis);
    # a vehicle without one leaves the term out (the measurement then exactly as without it)
    tilt = params.drag_thrust_axis
    if tilt is None and vcfg is not None and vcfg.has_thrust_axis:
        tilt = f(vcfg.drag_thrust_axis)
    p = params._replace(drag_body=f(c), drag_mu_scale=f(drag_mu_scale), drag_thrust_axis=tilt,
                        var_drag=f(DRAG_MODEL_STD**2) if params.var_drag is None else params.var_drag,
                        gate_drag=f(DRAG_GATE) if params.gate_drag is None else params.gate_drag,
                        wind_rw=f(WIND_RW) if params.wind_rw is None else params.wind_rw)
    ok = np.isfinite(mu)
    mode_ = "wind" if drag == "wind" else "still-air"
    info = {"model": mode_, "mu_source": source,
            "mu_mean": float(np.nanmean(mu)) if ok.any() else None, "mu_scale": float(drag_mu_scale),
            "body_drag_per_mass": [float(v) for v in c], "free_flight_fraction": float(ok.mean()),
            "sigma_model": float(np.sqrt(p.var_drag)), "gate_sigmas": float(p.gate_drag)}
    if tilt is not None:
        info["thrust_axis"] = [float(a) for a in np.asarray(tilt)]
    return DragSetup(mode_, mu, p, info, "")


def _rename(k: str) -> str | None:
    if "_ratio_" in k:
        return None
    if k.endswith("_cio"):
        return k[:-4] + "_cio_drag"
    if k.endswith("_imu"):
        return k[:-4] + "_drag"
    return None


def drag_metrics(m: dict, md: dict, setup: DragSetup, outs=None) -> None:
    """Add the drag-aided estimators' figures to the metrics ``m`` (in place).

    Args:
        m: the evaluation's metrics (CIO and IMU-only without drag).
        md: ``score``'s metrics of the drag-aided pair (CIO + drag as "cio", IMU + drag
            as "imu"), with the world-frame and tilt figures where computed.
        setup: the ``DragSetup`` (its ``info``, or its ``reason`` when not run).
        outs: ``(cio_drag, drag)`` INS outputs (their drag ``UpdateInfo``), or None.
    """
    if setup.mode is None:
        m["drag"] = {"model": "off", "reason": setup.reason}
        return
    for k, v in md.items():
        if k.startswith(_KEYS) and _rename(k) is not None:
            m[_rename(k)] = v
    for mode in ("flying", "rolling"):
        if mode in md and mode in m:
            for k, v in md[mode].items():
                if k.startswith("vel_rmse") and _rename(k) is not None:
                    m[mode][_rename(k)] = v
    ratio = lambda a, b: float(a / b) if b and np.isfinite(b) and b > 0 else float("nan")  # noqa: E731
    m["vel_rmse_ratio_drag_over_imu"] = ratio(m.get("vel_rmse_drag"), m.get("vel_rmse_imu"))
    m["vel_rmse_ratio_cio_drag_over_cio"] = ratio(m.get("vel_rmse_cio_drag"), m.get("vel_rmse_cio"))
    m["vel_rmse_final_over_rmse_drag"] = ratio(m.get("vel_rmse_final_drag"), m.get("vel_rmse_drag"))
    info = dict(setup.info)
    if outs is not None:
        for tag, out in zip(("cio_drag", "drag"), outs):
            d = getattr(out, "drag", None)
            if d is None:
                continue
            acc = np.asarray(d.accepted, bool)
            dof = np.asarray(d.dof)
            info[f"accepted_fraction_{tag}"] = float(acc.mean())
            info[f"gated_fraction_{tag}"] = float(((dof > 0) & ~acc).mean() / max((dof > 0).mean(), 1e-12))
            nis = np.asarray(d.nis)
            info[f"nis_mean_{tag}"] = float(np.mean(nis[dof > 0] / dof[dof > 0])) if (dof > 0).any() else None
    m["drag"] = info
