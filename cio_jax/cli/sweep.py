"""``cio sweep``: run ``cio_jax.sweeps.run_sweep`` on a spec and render the results.
The parser is ``cio_jax.cli.args.sweep``."""

from __future__ import annotations

import tomllib
from pathlib import Path

from cio_jax.cli._common import enable_x64
from cio_jax.cli._fields import flag_for
from cio_jax.cli._options import fmt_metric, plot_dir, print_json, progress
from cio_jax.errors import CioError, CLIError
from cio_jax.sweeps import ExecutorError, StoreError, load_spec, plot_sweep, run_sweep


def _with_value(e: CioError, args) -> CioError:
    """An error about the path or address given to a flag prints as ``--flag VALUE: why``
    (the library's detail starts with the value); any other as the CLI prints it."""
    flag, value = flag_for(e.field, "sweep"), getattr(args, e.field or "", None)
    if flag and value is not None and e.detail.startswith(f"{value}:"):
        return CLIError(f"{flag} {e.detail}")
    return e


def run(args) -> int:
    try:
        if not tomllib.loads(Path(args.spec).read_text(encoding="utf-8-sig")):
            raise CLIError(f"{args.spec}: an empty sweep spec (no keys); examples in sweeps/*.toml")
    except tomllib.TOMLDecodeError:
        pass  # load_spec names the TOML error
    spec = load_spec(args.spec)
    if args.scheduler is not None and not args.scheduler.strip():
        raise CLIError("--scheduler: expected an address such as tcp://HOST:8786")
    plot_dir = None
    if args.plot is not None:
        plot_dir = Path(args.plot) if args.plot else Path(args.out) / "plots"
        if plot_dir.exists() and not plot_dir.is_dir():
            raise CLIError(f"--plot {plot_dir}: exists and is not a directory")
    if args.episodes_dir is not None:
        ed = Path(args.episodes_dir)
        if ed.exists() and not ed.is_dir():
            raise CLIError(f"--episodes-dir {ed}: exists and is not a directory")
    enable_x64()
    with progress(0, f"sweep {spec.name}", args, unit="units", eta="postfix") as bar:
        def show(done, total, elapsed, eta):  # the engine's ETA counts only units still to run
            bar.set(done, total=total, ETA="?" if eta is None else f"{eta:,.0f} s")

        try:
            res = run_sweep(spec, args.out, resume=args.resume, workers=args.workers, scheduler=args.scheduler,
                            episodes_dir=args.episodes_dir, progress=show)
        except (StoreError, ExecutorError) as e:
            raise _with_value(e, args) from None
    if plot_dir is not None:
        res["plots"] = plot_sweep(spec, res["rows"], plot_dir)
    if args.json:
        print_json({k: v for k, v in res.items()})
        return 0
    render(spec, res)
    return 0


def render(spec, res) -> None:
    """The table as text: the first four metrics of the first 20 points, then the paths."""
    t = res["timing"]
    print(f"cio sweep {spec.name}: {res['points']} point(s) x {spec.episodes} episode(s), "
          f"{t['units_total']} unit(s) ({t['units_run']} run, {t['units_resumed']} resumed) "
          f"in {t['wall_s']:.1f} s ({t['executor']})")
    cols = [m for m in ("recall", "precision", "false_alarms_per_min", "onset_latency_s",
                        "wheel_torque_noise_over_theory", "vel_rmse_cio_m_s", "vel_rmse_imu_m_s")
            if m in spec.metrics][:4]
    names = [a.name for a in spec.axes]
    fmt = lambda v: (fmt_metric(v, ".4g").replace(" (undefined)", "") if isinstance(v, float) or v is None  # noqa: E731
                     else str(v))
    print("  " + "  ".join(f"{c:>22s}" for c in names + cols))
    for r in res["rows"][:20]:
        cells = [fmt(r.get(n)) for n in names]
        cells += [f"{fmt(r[c])} ± {fmt(r[c + '_se'])}" for c in cols]
        print("  " + "  ".join(f"{c:>22s}" for c in cells))
    if len(res["rows"]) > 20:
        print(f"  ... {len(res['rows']) - 20} more rows")
    print(f"  table: {res['csv']}  (and {res['json']})")
    for p in res.get("plots", []):
        print(f"  plot: {p}")
