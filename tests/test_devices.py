"""One JAX CPU device per core (``cio_jax.use_cpu_cores``): the batched filters split
their episodes across the devices with the numbers of a one-device run, and a device
count the user chose is left alone.  Each case runs in a fresh process (the device
count is read once, when JAX's backend starts; this session has one device)."""

import json
import os
import subprocess
import sys

import pytest

#: sharded against one device, float64: the partitioned program may fuse differently
#: (float32 differed by 2.4e-7 at most), so rounding, not equality
TOL_SHARDED_VS_ONE_DEVICE = 1e-12

_RUNNER = r"""
import json, sys
import cio_jax
set_to = cio_jax.use_cpu_cores()
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from functools import partial
from cio_jax.ekf import (EkfConfig, InsConfig, default_ins_params, default_params, make_inputs,
                         make_ins_inputs, ros_default_Q, run_batch, run_ins_batch, simulate_model)
from cio_jax._devices import episode_mesh
B, T = int(sys.argv[1]), 40
Q = ros_default_Q(jnp.float64)
x0, P0 = jnp.zeros(15), jnp.eye(15) * 1e-4
d = simulate_model(jax.random.PRNGKey(3), n_steps=T, n_episodes=B, dt=0.01, Q=Q, x0=x0, P0=P0)
coll = (np.arange(T)[None, :] + np.arange(B)[:, None]) % 9 < 2
normal = np.random.default_rng(0).normal(size=(B, T, 3))
u = make_inputs(d["time"], d["gyro"], d["accel"], None, coll, normal)
cfg = EkfConfig(contact="normal", gravity_coupling=True, store_cov=False)
ekf = jax.jit(lambda u: run_batch(cfg, default_params(), u, jnp.broadcast_to(x0, (B, 15)),
                                  jnp.broadcast_to(P0, (B, 15, 15))).x)(u)
ui = make_ins_inputs(d["time"], d["gyro"], d["accel"], collision=coll, normal=normal)
ins = jax.jit(lambda u: run_ins_batch(InsConfig(contact="normal", zupt=False), default_ins_params(), u,
                                      jnp.broadcast_to(jnp.zeros(16).at[6].set(1.0), (B, 16)),
                                      jnp.broadcast_to(jnp.eye(15) * 1e-4, (B, 15, 15))).v_body)(ui)
np.savez(sys.argv[2], ekf=np.asarray(ekf), ins=np.asarray(ins))
mesh = episode_mesh(B)
print(json.dumps({"set": set_to, "devices": jax.device_count(),
                  "split": 0 if mesh is None else int(mesh.devices.size)}))
"""


def _run(tmp_path, name, batch, **env):
    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "CIO_JAX_CPU_DEVICES")}
    e.update(env)
    out = tmp_path / f"{name}.npz"
    p = subprocess.run([sys.executable, "-c", _RUNNER, str(batch), str(out)], capture_output=True, text=True,
                       env=e, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    import numpy as np

    return json.loads(p.stdout.strip().splitlines()[-1]), np.load(out)


def test_batched_filters_split_across_cpu_devices_with_one_device_numbers(tmp_path):
    import numpy as np

    # 131 episodes: an odd count (the last device's share padded) over 2 devices
    info1, one = _run(tmp_path, "one", 131, CIO_JAX_CPU_DEVICES="1")
    info2, two = _run(tmp_path, "two", 131, CIO_JAX_CPU_DEVICES="2")
    assert info1 == {"set": None, "devices": 1, "split": 0}
    assert info2 == {"set": 2, "devices": 2, "split": 2}
    for k in ("ekf", "ins"):
        assert one[k].shape == two[k].shape == ((131, 40, 15) if k == "ekf" else (131, 40, 3))
        assert np.all(np.isfinite(one[k]))
        np.testing.assert_allclose(two[k], one[k], rtol=0, atol=TOL_SHARDED_VS_ONE_DEVICE, err_msg=k)


def test_a_device_count_the_user_chose_is_left_alone(tmp_path):
    info, _ = _run(tmp_path, "user", 8, CIO_JAX_CPU_DEVICES="2",
                   XLA_FLAGS="--xla_force_host_platform_device_count=3")
    assert info == {"set": None, "devices": 3, "split": 0}   # 8 episodes: too few to split
    info, _ = _run(tmp_path, "env", 8, CIO_JAX_CPU_DEVICES="2", JAX_NUM_CPU_DEVICES="1")
    assert info["set"] is None and info["devices"] == 1


def test_cpu_devices_setting_is_checked(monkeypatch):
    from cio_jax import _devices

    monkeypatch.setenv("CIO_JAX_CPU_DEVICES", "two")
    with pytest.raises(ValueError, match="CIO_JAX_CPU_DEVICES: expected a whole number >= 0"):
        _devices.requested()
    monkeypatch.setenv("CIO_JAX_CPU_DEVICES", "0")
    assert _devices.requested() == 1
    monkeypatch.delenv("CIO_JAX_CPU_DEVICES")
    assert _devices.requested() == _devices.core_count() >= 1
