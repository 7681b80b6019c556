"""``cio encoder``: the worked example end to end, errors naming the flag,
the plot."""

import json
import math

import pytest

from cio_jax.cli import main

EXAMPLE = ["encoder", "--ts", "0.01", "--tau", "0.1", "--signal", "0.05", "--inertia", "0.00975"]


def _json(capsys, argv):
    assert main(argv + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_worked_example_json(capsys):
    out = _json(capsys, EXAMPLE)
    r = out["results"]
    assert round(r["exact"]["bits_real"], 4) == 6.8175
    assert round(r["paper27"]["bits_real"], 4) == 6.7997
    assert round(r["paper10"]["bits_real"], 4) == 6.6544
    assert r["exact"]["bits"] == r["paper27"]["bits"] == r["paper10"]["bits"] == 7
    # at the integer choice the exact 3 sigma is below S
    assert r["exact"]["exact_n_sigma_at_bits"] < 0.05
    assert out["exact_over_white_variance"] == pytest.approx(1.02498, abs=1e-5)
    assert out["sensitivity"]["dbits_dtau"] < 0


def test_momentum_estimator_and_default_inertia(capsys):
    out = _json(capsys, EXAMPLE[:-2] + ["--estimator", "momentum", "--gain", "40"])
    assert out["inputs"]["inertia"] == pytest.approx(0.00975)     # Table 1 via the vehicle config
    assert out["inputs"]["gain"] == 40.0
    # a 40 /s observer is faster than 1/tau = 10 /s: noisier, more bits than the direct estimator
    direct = _json(capsys, EXAMPLE)
    assert out["results"]["exact"]["bits_real"] > direct["results"]["exact"]["bits_real"] + 1.0


def test_table_output(capsys):
    assert main(EXAMPLE) == 0
    text = capsys.readouterr().out
    assert "exact (Lyapunov" in text and "paper (27)" in text and "paper (10)" in text
    assert "6.8175" in text and "6.7997" in text and "6.6544" in text


@pytest.mark.parametrize("flag,value", [("--ts", "0"), ("--tau", "-0.1"), ("--signal", "nan"),
                                        ("--inertia", "0"), ("--gain", "-3"), ("--n-sigma", "0")])
def test_bad_values_name_the_flag(capsys, flag, value):
    argv = list(EXAMPLE)
    if flag in argv:
        argv[argv.index(flag) + 1] = value
    else:
        argv += [flag, value]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert flag in err and "expected" in err


def test_missing_required_flag_is_a_usage_error():
    assert main(["encoder", "--ts", "0.01", "--tau", "0.1"]) == 2  # main returns the usage error's code


def test_plot_theory_and_monte_carlo(tmp_path, capsys):
    f = tmp_path / "noise.png"
    out = _json(capsys, EXAMPLE + ["--plot", str(f), "--bits-range", "5", "8",
                                   "--mc-episodes", "2", "--mc-steps", "300"])
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    p = out["plot"]
    assert p["mc_bits"] == [5.0, 6.0, 7.0, 8.0]
    # the white-error Monte-Carlo points lie near the exact theory (2 episodes x 300 samples:
    # relative sd of the variance ~ 4 %, of 3 sigma ~ 2 %; 10 % is 5 sd)
    from cio_jax.quantization import torque_noise_std
    import jax

    with jax.enable_x64(True):
        for b, s in zip(p["mc_bits"], p["mc_white_n_sigma"]):
            assert s == pytest.approx(3 * float(torque_noise_std(b, 0.1, 0.01, 0.00975)), rel=0.1)
    assert all(math.isfinite(s) for s in p["mc_wheel_n_sigma"])
