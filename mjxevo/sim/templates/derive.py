"""What `mj_setConst` derives from a body's values, in JAX, for every world of an MJX batch
on its device.

A template backend's host writes a body's values into the template (mjxevo.sim.templates.writer);
what MuJoCo derives from them at the reference pose qpos0 (subtree masses, body and dof
invweight0, dof_M0, actuator_acc0, geom bounds, the lights' offsets from the centre of mass,
the model statistics) used to follow on the host, by `mj_setConst` body by body (0.3 ms a
body: a third of MJX's `prepare`, issue 19).  MuJoCo Warp has its own `set_const` for its
device; MJX-JAX has none, so `Derivation` computes the same quantities as a pure function of
one world's MJX model, vmapped over a batch by `MjxSimulator.device_batch`.

The template fixes the structure (a free root, one hinge per other node, joint
transmissions, box geoms for the robot), so the pass is short:

- the kinematics at qpos0 (every hinge at zero, the root at its spawn pose), level by level;
- the joint-space inertia ``M = sum_b J_b^T diag(m_b, I_b) J_b + armature`` from each body's
  Jacobian at its centre of mass, over the dofs of its path to the root (at most `L`);
- ``inv(M)`` by a Cholesky factorisation of the Jacobi-scaled ``M`` (float32 on the device;
  the scaling keeps the tiny parked nodes from costing the large ones their digits);
- from it, as `mj_setConst` does: ``dof_invweight0`` (inv(M)'s diagonal, averaged over a free
  joint's translations and rotations), ``body_invweight0`` (the mean diagonal of
  ``J inv(M) J^T``, translation and rotation apart), ``actuator_acc0`` (``|inv(M) moment|``);
- the statistics as MuJoCo's ``setStat`` computes them (as `writer._Model.statistics` does).

`mj_setConst` stays the oracle: tests/sim/test_derive.py compares every leaf of a batch
derived here with the host's, for random bodies on both terrains.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxevo.linalg import cholesky_lower, solve_lower

MINVAL = mujoco.mjMINVAL
FREE, HINGE = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_HINGE)
# The MJX leaves this pass fills (every leaf that mj_setConst or setStat would change).
DERIVED_LEAVES = ("body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0", "actuator_acc0", "geom_aabb", "geom_rbound",
                  "light_poscom0", "stat")


def quat_mul(a, b):
    """Hamilton products of quaternions [..., 4] (w, x, y, z)."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_to_mat(q):
    """Rotation matrices [..., 3, 3] of unit quaternions [..., 4]."""
    w, x, y, z = (q[..., i] for i in range(4))
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _unit(q):
    return q / jnp.sqrt(jnp.sum(q * q, -1, keepdims=True))


def _norm(v):
    return jnp.sqrt(jnp.sum(v * v, -1))


class Derivation:
    """The fixed structure of one template model (read once off the writer's compiled model,
    `writer._Model`); ``world(mx)`` derives one world's leaves, `batch` a whole batch's.
    ``parked_rbound``: the bounding radius a parked geom's row holds."""

    def __init__(self, target, parked_rbound: float):
        m = target.model
        self.parked_rbound = float(parked_rbound)  # a parked geom's bounding radius (the backend's convention)
        nbody, nv = m.nbody, m.nv
        self.nbody, self.nv = nbody, nv
        self.parent = np.array(m.body_parentid)
        jnt_body, jnt_type = np.array(m.jnt_bodyid), np.array(m.jnt_type)
        if not set(jnt_type.tolist()) <= {FREE, HINGE} or len(set(jnt_body.tolist())) != len(jnt_body):
            raise NotImplementedError("derive: templates of free and hinge joints, one joint a body")
        hinge_adr = np.array(m.jnt_qposadr)[jnt_type == HINGE]
        if (np.array(m.qpos0)[hinge_adr] != 0).any():
            raise NotImplementedError("derive: hinges must rest at zero in qpos0")
        if m.ncam or m.ntendon or m.neq or m.nflex or m.nmocap or (np.array(m.light_bodyid) != 0).any():
            raise NotImplementedError("derive: no cameras, tendons, equalities, flexes, mocap bodies or lights off the world body")
        if (np.array(m.actuator_trntype) != mujoco.mjtTrn.mjTRN_JOINT).any() or (jnt_type[np.array(m.actuator_trnid)[:, 0]] != HINGE).any():
            raise NotImplementedError("derive: actuators on hinge joints only")
        if m.nlight and ((np.array(m.light_mode) != mujoco.mjtCamLight.mjCAMLIGHT_FIXED).any() or (np.array(m.light_targetbodyid) > 0).any()):
            raise NotImplementedError("derive: fixed lights of the world body only")
        self.jnt_body, self.jnt_pos, self.jnt_axis = jnt_body, np.array(m.jnt_pos), np.array(m.jnt_axis)
        self.jnt_dofadr = np.array(m.jnt_dofadr)
        self.free = np.flatnonzero(jnt_type == FREE)
        free_bodies = {int(jnt_body[j]): int(np.array(m.jnt_qposadr)[j]) for j in self.free}
        # Bodies by depth (a body's parent lies one level up): the kinematics run level by level.
        depth = np.zeros(nbody, np.intp)
        for b in range(1, nbody):
            depth[b] = depth[self.parent[b]] + 1
        self.levels = []
        for level in range(1, int(depth.max()) + 1):
            ids = np.flatnonzero(depth == level)
            hinged = ids[[int(b) not in free_bodies for b in ids]]
            self.levels.append((hinged, self.parent[hinged], [(int(b), free_bodies[int(b)]) for b in ids if int(b) in free_bodies]))
        # Each dof: its joint, and whether it is a free joint's translation (axis e_k) or a
        # rotation (about the k-th axis of its body's frame, as MuJoCo's free joint turns).
        self.dof_jnt, self.dof_body = np.array(m.dof_jntid), np.array(m.dof_bodyid)
        offset = np.arange(nv) - self.jnt_dofadr[self.dof_jnt]
        free_dof = jnt_type[self.dof_jnt] == FREE
        self.translation = np.flatnonzero(free_dof & (offset < 3))
        self.translation_axis = offset[self.translation]
        self.free_rotation = np.flatnonzero(free_dof & (offset >= 3))
        self.rotation_axis = offset[self.free_rotation] - 3
        # Which dofs move which bodies (ancestors or the body itself), and subtree membership.
        ancestor = np.zeros((nbody, nbody), bool)  # [b, a]: a is b or an ancestor of b
        for b in range(nbody):
            a = b
            while True:
                ancestor[b, a] = True
                if a == 0:
                    break
                a = self.parent[a]
        moves = ancestor[:, self.dof_body] & (np.arange(nbody) > 0)[:, None]  # [nbody, nv]
        # Each body's path dofs, padded with dof nv (a zero column), and where its block of M lies.
        self.L = max(1, int(moves.sum(1).max()))
        self.path = np.full((nbody, self.L), nv, np.intp)
        for b in range(nbody):
            dofs = np.flatnonzero(moves[b])
            self.path[b, : len(dofs)] = dofs
        self.block_index = (self.path[:, :, None] * (nv + 1) + self.path[:, None, :]).ravel()
        self.in_subtree = ancestor.astype(np.float32)  # subtreemass = mass @ in_subtree
        self.armature = np.array(m.dof_armature, np.float32)
        self.weld_static = np.flatnonzero(np.array(m.body_weldid) == 0)
        self.actuator_dof = self.jnt_dofadr[np.array(m.actuator_trnid)[:, 0]]
        self.actuator_gear = np.abs(np.array(m.actuator_gear)[:, 0]).astype(np.float32)
        # The robot's geoms (boxes: closed-form bounds) and the statistics' structure.  What no
        # body changes (the terrain's geoms, the lights: fixed, of the world body) a world's
        # rows hold as its terrain's model has them, and `terrain_bounds` sums up the rest.
        self.robot_geoms = target.robot_geoms
        self.geom_owner = np.asarray(target.geom_owner)
        self.site_body = np.array(m.site_bodyid)
        self.joint_parent = self.parent[jnt_body]
        self._batch = jax.jit(jax.vmap(self.world))

    @staticmethod
    def terrain_bounds(target) -> np.ndarray:
        """[7] what the statistics take from a terrain's model (`writer._Model`): the low and
        high corners of its fixed geoms' bounds, and the extent its compiler found."""
        box = np.asarray(target.world_box)
        return np.concatenate([box.min(0), box.max(0), [target.model.stat.extent]]).astype(np.float32)

    # ---- one world ------------------------------------------------------------------------
    def kinematics(self, mx):
        """(xpos, xmat, xipos, ximat, xanchor, xaxis) of one world at its qpos0."""
        nb = self.nbody
        xpos = jnp.zeros((nb, 3))
        xquat = jnp.zeros((nb, 4)).at[0, 0].set(1.0)
        xmat = jnp.zeros((nb, 3, 3)).at[0].set(jnp.eye(3))
        for hinged, parent, free in self.levels:
            if len(hinged):
                xpos = xpos.at[hinged].set(xpos[parent] + jnp.einsum("bij,bj->bi", xmat[parent], mx.body_pos[hinged]))
                q = _unit(quat_mul(xquat[parent], mx.body_quat[hinged]))
                xquat, xmat = xquat.at[hinged].set(q), xmat.at[hinged].set(quat_to_mat(q))
            for b, adr in free:  # a free joint places its body at qpos0 (its body_pos / quat unused)
                q = _unit(mx.qpos0[adr + 3 : adr + 7])
                xpos, xquat, xmat = xpos.at[b].set(mx.qpos0[adr : adr + 3]), xquat.at[b].set(q), xmat.at[b].set(quat_to_mat(q))
        xipos = xpos + jnp.einsum("bij,bj->bi", xmat, mx.body_ipos)
        ximat = xmat @ quat_to_mat(mx.body_iquat)
        jb = self.jnt_body
        xanchor = xpos[jb] + jnp.einsum("jik,jk->ji", xmat[jb], self.jnt_pos)
        xaxis = jnp.einsum("jik,jk->ji", xmat[jb], self.jnt_axis)
        return xpos, xmat, xipos, ximat, xanchor, xaxis

    def jacobians(self, xmat, xipos, xanchor, xaxis):
        """(translational, rotational) Jacobians [nbody, L, 3] of each body's centre of mass
        over the dofs of its path to the root."""
        nv = self.nv
        angular = jnp.zeros((nv + 1, 3)).at[:nv].set(xaxis[self.dof_jnt])  # dof nv: the paths' padding
        angular = angular.at[self.free_rotation].set(xmat[self.dof_body[self.free_rotation], :, self.rotation_axis])
        angular = angular.at[self.translation].set(0.0)
        linear = jnp.zeros((nv + 1, 3)).at[self.translation, self.translation_axis].set(1.0)
        anchor = jnp.zeros((nv + 1, 3)).at[:nv].set(xanchor[self.dof_jnt])
        rotational = angular[self.path]
        translational = linear[self.path] + jnp.cross(rotational, xipos[:, None] - anchor[self.path])
        return translational, rotational

    def world(self, mx, bounds):
        """One world's MJX model with every `DERIVED_LEAVES` leaf derived from its values
        (``bounds``: its terrain's `terrain_bounds`)."""
        nv, w = self.nv, self.nv + 1
        xpos, xmat, xipos, ximat, xanchor, xaxis = self.kinematics(mx)
        jp, jr = self.jacobians(xmat, xipos, xanchor, xaxis)
        mass, inertia = mx.body_mass, mx.body_inertia
        scaled = ximat * jnp.sqrt(inertia)[:, None, :]  # the world inertia is scaled @ scaled^T
        K = jnp.concatenate([jp * jnp.sqrt(mass)[:, None, None], jr @ scaled], -1)  # [nbody, L, 6]
        blocks = K @ jnp.swapaxes(K, -1, -2)  # [nbody, L, L]
        M = jnp.zeros(w * w).at[self.block_index].add(blocks.ravel()).reshape(w, w)[:nv, :nv] + jnp.diag(self.armature)
        # inv(M) = D inv(D M D) D with D = diag(M)^-1/2: the scaled matrix has a unit diagonal.
        d = 1.0 / jnp.sqrt(jnp.diag(M))
        L = cholesky_lower(M * d[:, None] * d[None, :])
        inverse = solve_lower(L, solve_lower(L, jnp.eye(nv)), transpose=True) * d[:, None] * d[None, :]
        inverse = 0.5 * (inverse + inverse.T)
        diag = jnp.diag(inverse)
        dof_invweight0 = diag
        for j in self.free:
            adr = int(self.jnt_dofadr[j])
            dof_invweight0 = dof_invweight0.at[adr : adr + 3].set(jnp.mean(diag[adr : adr + 3]))
            dof_invweight0 = dof_invweight0.at[adr + 3 : adr + 6].set(jnp.mean(diag[adr + 3 : adr + 6]))
        J = jnp.concatenate([jp, jr], -1)  # [nbody, L, 6]
        padded = jnp.zeros((w, w)).at[:nv, :nv].set(inverse)
        sub = padded[self.path[:, :, None], self.path[:, None, :]]  # [nbody, L, L]
        A = jnp.sum((sub @ J) * J, -2)  # [nbody, 6]: the diagonal of J inv(M) J^T
        trans, rot = jnp.mean(A[:, :3], -1), jnp.mean(A[:, 3:], -1)
        trans, rot = jnp.where((trans < MINVAL) & (rot > MINVAL), rot, trans), jnp.where((rot < MINVAL) & (trans > MINVAL), trans, rot)
        body_invweight0 = jnp.stack([trans, rot], -1).at[self.weld_static].set(0.0)
        subtreemass = mass @ self.in_subtree
        com = jnp.sum(mass[:, None] * xipos, 0) / jnp.maximum(subtreemass[0], MINVAL)  # the world's subtree
        # Boxes: the bounding box is the half sizes about the centre, the radius its half diagonal.
        half = mx.geom_size[self.robot_geoms]
        rbound = _norm(half)
        parked = mx.geom_rgba[self.robot_geoms, 3] == 0
        aabb = mx.geom_aabb.reshape(-1, 6).at[self.robot_geoms].set(jnp.concatenate([jnp.zeros_like(half), half], -1))
        geom_rbound = mx.geom_rbound.at[self.robot_geoms].set(jnp.where(parked, self.parked_rbound, rbound))
        stat = self.statistics(mx, bounds, xpos, xmat, xipos, xanchor, rbound, jnp.diag(M))
        return mx.replace(
            body_subtreemass=subtreemass, body_invweight0=body_invweight0, dof_invweight0=dof_invweight0, dof_M0=jnp.diag(M),
            actuator_acc0=self.actuator_gear * _norm(inverse[:, self.actuator_dof].T),
            geom_aabb=aabb.reshape(mx.geom_aabb.shape), geom_rbound=geom_rbound,
            light_poscom0=mx.light_pos0 - com,  # a fixed light of the world body: light_pos0 is where it is
            stat=stat,
        )

    def statistics(self, mx, bounds, xpos, xmat, xipos, xanchor, rbound, mass_diagonal):
        """The model statistics at qpos0, as MuJoCo's `setStat` computes them."""
        robot_body = self.geom_owner
        robot = xpos[robot_body] + jnp.einsum("gij,gj->gi", xmat[robot_body], mx.geom_pos[self.robot_geoms])
        site_xpos = xpos[self.site_body] + jnp.einsum("sij,sj->si", xmat[self.site_body], mx.site_pos)
        r = rbound[:, None]
        points = jnp.concatenate([xpos[1:], xipos[1:], xanchor, site_xpos, robot - r, robot + r, bounds[None, :3], bounds[None, 3:6]], 0)
        lo, hi = points.min(0), points.max(0)
        extent = jnp.where(hi[0] > lo[0], jnp.maximum(1e-5, jnp.max(hi - lo)), bounds[6])
        # A body's size: its largest centre-of-mass distance to its own and its children's
        # joints, and to the far side of its geoms.
        size = jnp.zeros(self.nbody).at[self.jnt_body].set(_norm(xipos[self.jnt_body] - xanchor))
        size = size.at[self.joint_parent].max(_norm(xipos[self.joint_parent] - xanchor))
        size = size.at[robot_body].max(rbound + _norm(xipos[robot_body] - robot))
        size = jnp.maximum(size.at[0].set(0.0), 1e-5).at[0].set(0.0)
        meansize = jnp.sum(size[1:]) / (self.nbody - 1)
        return mx.stat.replace(center=(lo + hi) * 0.5, extent=jnp.maximum(extent, 2 * meansize), meansize=meansize,
                               meanmass=jnp.sum(mx.body_mass[1:]) / (self.nbody - 1), meaninertia=jnp.sum(mass_diagonal) / self.nv)

    def batch(self, model, bounds):
        """A batch's MJX model (every leaf with a leading world axis), every world derived
        (``bounds`` [B, 7]: each world's `terrain_bounds`)."""
        return self._batch(model, bounds)


__all__ = ["DERIVED_LEAVES", "Derivation", "quat_mul", "quat_to_mat"]
