"""Plain-jnp Cholesky factorisations (mjxevo.linalg) against LAPACK, and the MJX switch."""

import jax
import jax.numpy as jnp
import jax.scipy.linalg
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjxevo import linalg


def _spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def test_cholesky_lower_matches_lapack_and_flags_non_spd():
    rng = np.random.default_rng(7)
    for n in (1, 7, 50):
        k = _spd(rng, n)
        ref = np.linalg.cholesky(k)
        ours = np.asarray(jax.jit(linalg.cholesky_lower)(jnp.asarray(k, jnp.float32)))
        assert np.abs(ours - ref).max() < 1e-5 * np.abs(ref).max()  # float32
        assert not np.triu(ours, 1).any()
    batch = jnp.asarray(np.stack([np.eye(3) * 2.0, np.array([[1.0, 2.0, 0], [2.0, 1.0, 0], [0, 0, 1.0]])]))
    out = np.asarray(jax.vmap(linalg.cholesky_lower)(batch))
    assert np.allclose(out[0], np.eye(3) * np.sqrt(2.0)) and not np.isfinite(out[1]).all()


@pytest.mark.parametrize("lower", [False, True])
def test_cho_factor_and_solve_match_jax_scipy(lower):
    rng = np.random.default_rng(11)
    for n, rhs in ((1, ()), (9, ()), (27, (3,))):
        k = jnp.asarray(_spd(rng, n), jnp.float32)
        b = jnp.asarray(rng.normal(size=(n,) + rhs), jnp.float32)
        c, lo = linalg.cho_factor(k, lower=lower)
        assert lo == lower
        ref_c, _ = jax.scipy.linalg.cho_factor(k, lower=lower)
        tri = np.tril if lower else np.triu
        assert np.allclose(tri(np.asarray(c)), tri(np.asarray(ref_c)), rtol=1e-5, atol=1e-5)
        x = np.asarray(linalg.cho_solve((c, lower), b))
        np.testing.assert_allclose(np.asarray(k) @ x, np.asarray(b), rtol=1e-3, atol=1e-4)
        # Only the factor's own triangle is read (MJX's host-side factor leaves junk in the other).
        junk = np.asarray(c) + (np.triu(np.ones((n, n)), 1) if lower else np.tril(np.ones((n, n)), -1)) * 7.0
        np.testing.assert_allclose(np.asarray(linalg.cho_solve((jnp.asarray(junk), lower), b)), x, rtol=1e-5, atol=1e-6)
    # vmapped, as inside a batched rollout
    ks = jnp.asarray(np.stack([_spd(rng, 6) for _ in range(4)]), jnp.float32)
    bs = jnp.asarray(rng.normal(size=(4, 6)), jnp.float32)
    xs = jax.vmap(lambda k, b: linalg.cho_solve(linalg.cho_factor(k, lower=lower), b))(ks, bs)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", np.asarray(ks), np.asarray(xs)), np.asarray(bs), rtol=1e-3, atol=1e-4)


def test_switch_is_scoped_and_mjx_steps_agree():
    original = jax.scipy.linalg.cho_factor, jax.scipy.linalg.cho_solve
    with pytest.raises(RuntimeError):
        with linalg.plain_cholesky_in_jax_scipy():
            assert jax.scipy.linalg.cho_factor is linalg.cho_factor
            raise RuntimeError("restored even on an error")
    assert (jax.scipy.linalg.cho_factor, jax.scipy.linalg.cho_solve) == original
    with linalg.plain_cholesky_in_jax_scipy(enabled=False):
        assert jax.scipy.linalg.cho_factor is original[0]

    # A two-link arm with a free base on a plane, implicit-fast + Newton (every factorisation MJX has).
    xml = """<mujoco><option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="4"/>
      <worldbody><geom type="plane" size="5 5 .1"/>
        <body pos="0 0 .2"><freejoint/><geom type="box" size=".1 .1 .05"/>
          <body pos=".1 0 0"><joint type="hinge" axis="0 1 0" damping=".1"/><geom type="box" size=".05 .03 .03" pos=".05 0 0"/>
            <body pos=".1 0 0"><joint type="hinge" axis="0 0 1" damping=".1"/><geom type="capsule" size=".02 .05" pos=".05 0 0"/></body>
          </body></body></worldbody>
      <actuator><position joint="" kp="1" ctrlrange="-1 1"/></actuator></mujoco>""".replace('joint=""', 'joint="j"')
    xml = xml.replace('<joint type="hinge" axis="0 1 0"', '<joint name="j" type="hinge" axis="0 1 0"')
    m = mjx.put_model(mujoco.MjModel.from_xml_string(xml))
    d0 = mjx.make_data(m).replace(ctrl=jnp.array([0.7]))

    def make_run():  # a new function object per trace: JAX caches traces per function
        return jax.jit(lambda d: jax.lax.fori_loop(0, 40, lambda _, d: mjx.step(m, d), d))

    lapack = make_run()
    assert "potrf" in lapack.lower(d0).as_text()
    ref = lapack(d0)
    with linalg.plain_cholesky_in_jax_scipy():
        plain = make_run()
        assert "potrf" not in plain.lower(d0).as_text()
        ours = plain(d0)
    np.testing.assert_allclose(np.asarray(ours.qpos), np.asarray(ref.qpos), atol=2e-4)
    np.testing.assert_allclose(np.asarray(ours.qvel), np.asarray(ref.qvel), atol=5e-3)
    assert np.abs(np.asarray(ref.qvel)).max() > 1e-2  # it moved: the comparison means something
