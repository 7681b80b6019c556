"""Monte-Carlo sweeps: specs, exact merging, reuse of simulations, no
recompilation of traced axes, identical tables with 1 / 2 workers / a Dask
LocalCluster, and SIGKILL-and-resume.  Sweeps here are tiny (a few episodes)."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cio_jax.sweeps import SpecError, run_sweep, spec_from_dict, units, velocity
from cio_jax.sweeps.plan import Plan, Unit, make_plan
from cio_jax.sweeps.results import QUANTITIES, merge, ratio_stats

REPO = Path(__file__).resolve().parents[1]

TINY = {
    "name": "tiny", "episodes": 5, "chunk": 2, "seed": 3,
    "scenario": {"family": "wall", "duration": 2.5, "speed": [1.5, 3.0]},
    "axes": {"sensors.encoder_bits": [8, 12], "observer.k_force": [10.0, 30.0]},
}
TINY_TOML = """
name = "tiny"
episodes = 5
chunk = 2
seed = 3
[scenario]
family = "wall"
duration = 2.5
speed = [1.5, 3.0]
[axes]
"sensors.encoder_bits" = [8, 12]
"observer.k_force" = [10.0, 30.0]
"""
REL_SE_TOL = 1e-12   # merged vs whole-batch statistics: same sums, float64 rounding only


# ----------------------------------------------------------------------- specs

@pytest.mark.parametrize("bad, key", [
    ({"axes": {"observer.k_forc": [1.0]}}, "axes.observer.k_forc"),
    ({"axes": {"observer": {"k_forc": [1.0]}}}, "axes.observer.k_forc"),
    ({"axes": {"sensors.encoder_bits": []}}, "axes.sensors.encoder_bits: empty axis"),
    ({"axes": {"sensors.encoder_bits": [8, "x"]}}, "axes.sensors.encoder_bits[1]: expected an integer"),
    ({"axes": {"observer.k_force": [1.0, float("nan")]}}, "axes.observer.k_force[1]: expected a finite number"),
    ({"axes": {"detector.terms": [["force", "torque"]]}}, "axes.detector.terms[0]"),
    ({"episodes": 0}, "episodes: expected an integer >= 1"),
    ({"episodes": "many"}, "episodes: expected an integer"),
    ({"metrics": ["recall", "f1"]}, "metrics: unknown metric 'f1'"),
    ({"design": {"kind": "latin"}}, "design.kind"),
    ({"scenario": {"family": "moon"}}, "scenario"),
    ({"scenario": {"speeed": [1, 2]}}, "scenario.speeed: unknown parameter"),
    ({"fixed": {"observer.k_force": 1.0}, "axes": {"observer.k_force": [2.0]}}, "axes.observer.k_force: also in"),
    ({"bogus": 1}, "bogus: unknown key"),
    ({"axes": {"observer.k_force": {"low": 1.0, "high": 2.0}}}, "axes.observer.k_force: a grid axis"),
])
def test_bad_spec_names_the_key(bad, key):
    with pytest.raises(SpecError) as e:
        spec_from_dict({"episodes": 4, **bad})
    msg = str(e.value)
    assert key in msg and "\n" not in msg


@pytest.mark.parametrize("name", ["reference", "encoder_resolution", "detection_terms", "thresholds", "gains"])
def test_shipped_specs_load(name):
    from cio_jax.sweeps import load_spec

    s = load_spec(REPO / "sweeps" / f"{name}.toml")
    assert s.name == name and len(s.points()) >= 8


def test_designs():
    g = spec_from_dict({"axes": {"sensors.encoder_bits": [6, 8, 10], "observer.k_wheel": [5.0, 10.0]}})
    pts = g.points()
    assert len(pts) == 6 and pts[0] == {"sensors.encoder_bits": 6, "observer.k_wheel": 5.0}
    for kind in ("random", "sobol"):
        s = spec_from_dict({"design": {"kind": kind, "samples": 8, "seed": 4},
                            "axes": {"observer.k_wheel": {"low": 1.0, "high": 100.0, "log": True},
                                     "sensors.encoder_bits": {"low": 6, "high": 18},
                                     "observer.wheel_form": {"values": ["momentum", "direct"]}}})
        pts = s.points()
        assert len(pts) == 8 and pts == s.points()          # reproducible
        assert all(1.0 <= p["observer.k_wheel"] <= 100.0 for p in pts)
        assert all(isinstance(p["sensors.encoder_bits"], int) and 6 <= p["sensors.encoder_bits"] <= 18 for p in pts)
        assert {p["observer.wheel_form"] for p in pts} <= {"momentum", "direct"}


def test_merged_chunk_statistics_equal_the_whole():
    rng = np.random.default_rng(0)
    E = 37
    num = rng.poisson(2.0, E).astype(float)
    den = num + rng.poisson(1.0, E)
    whole = np.array([num.sum(), den.sum(), (num**2).sum(), (den**2).sum(), (num * den).sum(), E])
    # direct formula over all episodes
    R = num.sum() / den.sum()
    se = np.sqrt(np.sum((num - R * den) ** 2) / (E * (E - 1))) / den.mean()
    r_all, se_all = ratio_stats(whole)
    assert r_all == pytest.approx(R, rel=REL_SE_TOL) and se_all == pytest.approx(se, rel=1e-9)
    # the same episodes in ragged chunks, merged in unit order whatever order they finished in
    cuts = [0, 5, 6, 20, 37]
    plan = Plan([{}], [{}], [{}], [0], [Unit(f"g0_c{i}", 0, i, a, b)
                                        for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:]))])
    results = []
    for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        n, d = num[a:b], den[a:b]
        s = np.zeros((1, len(QUANTITIES), 6))
        s[0, 0] = (n.sum(), d.sum(), (n * n).sum(), (d * d).sum(), (n * d).sum(), b - a)
        results.append({"unit": {"id": f"g0_c{i}"}, "point_ids": np.array([0]), "sums": s})
    fwd = merge(plan, results)
    rev = merge(plan, results[::-1])
    assert np.array_equal(fwd, rev)
    r_m, se_m = ratio_stats(fwd[0, 0])
    assert r_m == pytest.approx(r_all, rel=REL_SE_TOL) and se_m == pytest.approx(se_all, rel=REL_SE_TOL)


# ------------------------------------------------------------------ the engine

@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny sweep, uninterrupted, in this process."""
    out = tmp_path_factory.mktemp("sweep") / "ref"
    calls = []
    real = units.simulate_truth

    def counting(*a, **k):
        calls.append(a[3:5])
        return real(*a, **k)

    units.simulate_truth = counting
    try:
        t0 = units.POINT_BATCH.traces
        res = run_sweep(spec_from_dict(TINY), out)
        traces = units.POINT_BATCH.traces - t0
    finally:
        units.simulate_truth = real
    return out, res, calls, traces


def test_sensor_axis_reuses_episodes_and_traced_axes_do_not_recompile(reference):
    out, res, calls, traces = reference
    # 4 points (2 encoder resolutions x 2 gains) x 3 chunks (2, 2, 1 episodes): simulated once per chunk
    assert sorted(calls) == [(0, 2), (2, 4), (4, 5)]
    # every point of every chunk, the ragged last one included, through one compiled function
    assert traces == 1
    assert res["points"] == 4 and all(r["episodes"] == 5 for r in res["rows"])
    rows = res["rows"]
    # encoder resolution: torque noise falls with bits; k_force leaves it alone (same episodes, same noise)
    by = {(r["sensors.encoder_bits"], r["observer.k_force"]): r for r in rows}
    assert by[(12, 10.0)]["wheel_torque_noise_Nm"] < by[(8, 10.0)]["wheel_torque_noise_Nm"]
    assert by[(8, 10.0)]["wheel_torque_noise_Nm"] == by[(8, 30.0)]["wheel_torque_noise_Nm"]
    assert by[(8, 10.0)]["recall"] is not None and 0.0 <= by[(8, 10.0)]["recall"] <= 1.0


F32_REL_TOL = 1e-4   # float32 vs float64 observers: rounding only (detection counts identical here)


def _metric_rows(res):
    from cio_jax.sweeps.results import metric_columns

    cols = metric_columns(spec_from_dict(TINY))
    return [{c: r[c] for c in cols} for r in res["rows"]]


def test_traced_encoder_bits_give_the_table_of_the_full_sensor_model(reference, tmp_path):
    """Encoder bits as a traced axis quantise the recorded wheel angles alone, the IMU
    readings shared by every point; a sensor-noise axis (here one value: the default)
    runs the whole sensor model per point.  Same episodes, same table."""
    d = {**TINY, "axes": {**TINY["axes"], "sensors.accel_density": [2.0e-3]}}
    per_point = run_sweep(spec_from_dict(d), tmp_path / "full", episodes_dir=None)
    assert _metric_rows(per_point) == _metric_rows(reference[1])


def test_float32_estimators_agree_with_float64(reference, tmp_path):
    f64 = run_sweep(spec_from_dict({**TINY, "estimator_dtype": "float64"}), tmp_path / "f64")
    for a, b in zip(_metric_rows(reference[1]), _metric_rows(f64)):
        for k, x in a.items():
            y = b[k]
            assert (x is None) == (y is None), k
            if x is not None:
                assert abs(x - y) <= F32_REL_TOL * max(abs(y), 1e-12), (k, x, y)


def test_worker_processes_run_single_threaded_with_the_compilation_cache(tmp_path, monkeypatch):
    from cio_jax.sweeps import executors

    monkeypatch.delenv("CIO_JAX_CACHE", raising=False)
    monkeypatch.setenv("CIO_SWEEP_JAX_CACHE", str(tmp_path / "xla"))   # the earlier name still works
    with executors.worker_pool(2) as ex:
        s = ex.submit(executors.worker_settings).result()
    assert s["pid"] != os.getpid()
    assert "--xla_cpu_multi_thread_eigen=false" in s["XLA_FLAGS"]
    if hasattr(os, "sched_setaffinity"):
        # XLA's intra-op pool was sized for one core, and the worker is not pinned
        assert s["backend_cpus"] == 1
        assert s["affinity"] == sorted(os.sched_getaffinity(0))
        assert all(a == s["affinity"] for a in s["thread_affinities"]), s["thread_affinities"]   # XLA's threads too
        # ... and it shows: a jitted loop keeps at most about one core busy (with the
        # XLA_FLAGS alone it kept 1.9 of 2 busy).  One thread cannot exceed its wall
        # time, so this only fails if XLA computes on several threads.
        if (os.cpu_count() or 1) >= 2:
            assert s["busy_cpu_s"] <= 1.25 * s["busy_wall_s"], s
    assert s["OMP_NUM_THREADS"] == s["MKL_NUM_THREADS"] == s["OPENBLAS_NUM_THREADS"] == "1"
    assert s["CIO_SWEEP_SIM_THREADS"] == str(max(1, (os.cpu_count() or 1) // 2))
    assert os.path.dirname(s["jax_cache_dir"]) == str(tmp_path / "xla")   # one subdirectory per XLA configuration
    import jax
    assert not jax.config.jax_compilation_cache_dir   # the caller's process never turns the cache on


def test_static_axis_is_a_group_with_its_own_compile(tmp_path):
    d = {**TINY, "episodes": 2, "chunk": 2,
         "axes": {"observer.wheel_form": ["momentum", "direct"], "observer.k_wheel": [10.0, 20.0]}}
    t0 = units.POINT_BATCH.traces
    res = run_sweep(spec_from_dict(d), tmp_path / "o")
    assert units.POINT_BATCH.traces - t0 == 2
    assert res["points"] == 4


def test_same_table_with_two_worker_processes_and_a_local_cluster(reference, tmp_path):
    from distributed import Client, LocalCluster

    ref_out = reference[0]
    ref_csv = (ref_out / "results.csv").read_bytes()
    ref_json = (ref_out / "results.json").read_bytes()
    r2 = run_sweep(spec_from_dict(TINY), tmp_path / "w2", workers=2)
    assert len(r2["timing"]["worker_pids"]) >= 1 and os.getpid() not in r2["timing"]["worker_pids"]
    # timing.json: every unit run, by a worker, with when it began and ended
    units = json.loads((tmp_path / "w2" / "timing.json").read_text())["units"]
    assert sorted(u["id"] for u in units) == sorted(u.id for u in make_plan(spec_from_dict(TINY)).units)
    assert {u["pid"] for u in units} == set(r2["timing"]["worker_pids"])
    assert all(0.0 <= u["began_s"] < u["ended_s"] <= r2["timing"]["wall_s"] + 1.0 for u in units), units
    assert (tmp_path / "w2" / "results.csv").read_bytes() == ref_csv
    assert (tmp_path / "w2" / "results.json").read_bytes() == ref_json
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cl, \
            Client(cl) as client:
        run_sweep(spec_from_dict(TINY), tmp_path / "dask", scheduler=client)
    assert (tmp_path / "dask" / "results.csv").read_bytes() == ref_csv


def test_a_worker_that_dies_is_a_clear_error_naming_the_main_guard(tmp_path):
    """run_sweep(workers=2) from a script without an ``if __name__ == "__main__":`` guard:
    the spawned workers import the script again and die; the caller gets one
    ExecutorError that says why and how to go on, not a BrokenProcessPool."""
    script = tmp_path / "noguard.py"
    script.write_text(
        "import sys\n"
        "from cio_jax.sweeps import run_sweep, spec_from_dict\n"
        "from cio_jax.sweeps.executors import ExecutorError\n"
        f"spec = spec_from_dict({TINY!r})\n"
        "try:\n"
        f"    run_sweep(spec, {str(tmp_path / 'o')!r}, workers=2)\n"
        "except ExecutorError as e:\n"
        "    print('EXECUTOR-ERROR', e.field, e)\n"
        "    sys.exit(3)\n")
    env = {**os.environ, "MUJOCO_GL": "disable", "CIO_JAX_CACHE": "off"}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, env=env,
                       cwd=tmp_path)
    assert r.returncode == 3, (r.stdout, r.stderr[-2000:])
    assert "EXECUTOR-ERROR workers workers:" in r.stdout and "__main__" in r.stdout and "--resume" in r.stdout
    assert (tmp_path / "o" / "manifest.json").is_file()   # the sweep's directory is there to resume


def test_sigkill_and_resume_gives_the_uninterrupted_table(reference, tmp_path):
    ref_csv = (reference[0] / "results.csv").read_bytes()
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY_TOML)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-c", "import sys; from cio_jax.cli import main; sys.exit(main())", "sweep", str(spec), "--out", str(out), "--quiet", "--resume"]
    # (a `cio` process keeps its compiles: here in a cache of the test's own, which the
    # kills may leave with half-written entries; JAX then recompiles, same table)
    env = {**os.environ, "MUJOCO_GL": "disable", "CIO_JAX_CACHE": str(tmp_path / "xla")}
    rng = random.Random(12)
    kills = 0
    for _ in range(3):
        p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(rng.uniform(2.0, 14.0))
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            kills += 1
        p.wait()
        # nothing half-written: every unit file is complete (a killed write leaves only a hidden .tmp)
        for f in (out / "units").glob("*.npz"):
            assert np.load(f)["sums"].ndim == 3, f
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "results.csv").read_bytes() == ref_csv
    assert not list((out / "units").glob(".*.tmp"))        # stale temporaries removed on resume
    assert kills >= 1


def test_cli_refuses_an_existing_sweep_without_resume(reference, capsys):
    from cio_jax.cli import main

    ref_out = reference[0]
    spec = ref_out.parent / "tiny.toml"
    spec.write_text(TINY_TOML)
    assert main(["sweep", str(spec), "--out", str(ref_out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume" in err[0]
    spec.write_text(TINY_TOML.replace('"observer.k_force" = [10.0, 30.0]', '"observer.k_forse" = [1.0]'))
    assert main(["sweep", str(spec), "--out", str(ref_out.parent / "new")]) == 2
    assert "axes.observer.k_forse: unknown parameter" in capsys.readouterr().err


def test_resume_refuses_a_directory_of_another_format(reference, capsys):
    """A sweep directory written with another set of metrics (an older cio_jax: its unit
    files lack columns) is refused on --resume, naming both formats; nothing is run."""
    import json
    import shutil

    from cio_jax.cli import main
    from cio_jax.sweeps.store import MANIFEST_VERSION

    ref_out = reference[0]
    old = ref_out.parent / "old_format"
    shutil.copytree(ref_out, old)
    man = json.loads((old / "manifest.json").read_text())
    man["version"] = MANIFEST_VERSION - 1
    (old / "manifest.json").write_text(json.dumps(man))
    spec = ref_out.parent / "tiny_old.toml"
    spec.write_text(TINY_TOML)
    before = sorted(p.name for p in (old / "units").iterdir())
    assert main(["sweep", str(spec), "--out", str(old), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"format {MANIFEST_VERSION - 1}" in err[0] and "new directory" in err[0]
    assert sorted(p.name for p in (old / "units").iterdir()) == before


def test_force_direction_error_is_against_the_true_force_not_the_normal():
    """episode_counts' force_dir_sum: the angle between the estimated and the true impulse
    vectors.  A true force 20 deg off the wall normal (friction), estimated exactly: the
    force-direction error is 0 and the wall-normal error is the friction angle (20 deg)."""
    from cio_jax.detection import episode_counts

    T, dt = 100, 0.01
    c = np.zeros((1, T), bool)
    c[0, 40:45] = True
    a = np.radians(20.0)
    f = np.zeros((1, T, 3))
    f[0, 40:45] = 50.0 * np.array([np.cos(a), np.sin(a), 0.0])
    normal = np.zeros((1, T, 3))
    normal[0, 40:45] = [1.0, 0.0, 0.0]
    truth = {"in_collision": c, "contact_force": f, "normal": normal}
    out = units._Out(onset=c & (np.arange(T) == 40), in_event=c, f_hat=f)
    cnt = episode_counts(out, truth, dt)
    assert cnt["n_force_dir"][0] == 1 and cnt["force_dir_sum"][0] == pytest.approx(0.0, abs=1e-6)
    assert cnt["angle_sum"][0] / cnt["n_angle"][0] == pytest.approx(20.0, abs=1e-6)
    # an estimate rotated by 30 deg about z reads 30 deg
    r = np.radians(30.0)
    rot = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    cnt2 = episode_counts(out._replace(f_hat=f @ rot.T), truth, dt)
    assert cnt2["force_dir_sum"][0] == pytest.approx(30.0, abs=1e-6)


# ----------------------------------------------------------------------- velocity estimator

def test_velocity_metrics_use_the_ins_by_default_and_the_ekf_when_asked(tmp_path):
    """vel_rmse_* with the strapdown INS (default) and ekf.estimator = "ekf" (the 15-state
    filter) on the same episodes: both finite, different numbers (two estimators, not one),
    and an EKF-only option with the INS is refused naming the key."""
    d = {**TINY, "episodes": 2, "chunk": 2, "axes": {"ekf.estimator": ["ins", "ekf"]},
         "metrics": ["vel_rmse_cio_m_s", "vel_rmse_imu_m_s"]}
    rows = run_sweep(spec_from_dict(d), tmp_path / "v")["rows"]
    assert len(rows) == 2
    for r in rows:
        assert all(np.isfinite(r[k]) and r[k] > 0 for k in ("vel_rmse_cio_m_s", "vel_rmse_imu_m_s"))
    assert abs(rows[0]["vel_rmse_imu_m_s"] - rows[1]["vel_rmse_imu_m_s"]) > 1e-6
    assert velocity.DEFAULT_VEL_ESTIMATOR == "ins"
    with pytest.raises(SpecError, match=r"fixed.ekf.gyro_std: applies to ekf.estimator = \"ekf\" only"):
        spec_from_dict({**d, "axes": {}, "fixed": {"ekf.gyro_std": 0.01}})
    with pytest.raises(SpecError, match=r"axes.ekf.start: applies to ekf.estimator = \"ins\" only"):
        spec_from_dict({**d, "fixed": {"ekf.estimator": "ekf"}, "axes": {"ekf.start": ["align"]}})


def test_drag_metrics_leave_the_existing_velocity_metrics_unchanged(tmp_path):
    """The drag-aided pair (vel_rmse_drag_m_s, vel_rmse_cio_drag_m_s) beside CIO and
    IMU-only: the existing two metrics are the same numbers as in a sweep without the
    drag metrics, at every ekf.drag_mu_scale (the baseline does not depend on it), and the
    drag metrics move with the scale."""
    base = {**TINY, "episodes": 2, "chunk": 2, "axes": {}, "metrics": ["vel_rmse_cio_m_s", "vel_rmse_imu_m_s"]}
    ref = run_sweep(spec_from_dict(base), tmp_path / "a")["rows"]
    d = {**base, "axes": {"ekf.drag_mu_scale": [0.7, 1.3]},
         "metrics": ["vel_rmse_cio_m_s", "vel_rmse_imu_m_s", "vel_rmse_drag_m_s", "vel_rmse_cio_drag_m_s"]}
    rows = run_sweep(spec_from_dict(d), tmp_path / "b")["rows"]
    assert len(ref) == 1 and len(rows) == 2
    for r in rows:
        for k in ("vel_rmse_cio_m_s", "vel_rmse_imu_m_s"):
            assert r[k] == ref[0][k]
        assert all(np.isfinite(r[k]) and r[k] > 0 for k in ("vel_rmse_drag_m_s", "vel_rmse_cio_drag_m_s"))
    assert rows[0]["vel_rmse_drag_m_s"] != rows[1]["vel_rmse_drag_m_s"]
    with pytest.raises(SpecError, match=r"axes.ekf.drag_mu_scale: applies to ekf.estimator = \"ins\" only"):
        spec_from_dict({**d, "fixed": {"ekf.estimator": "ekf"}})
