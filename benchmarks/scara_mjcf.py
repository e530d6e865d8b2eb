"""An MJCF model of the same RRP SCARA arm, checked against the kernel's dynamics."""

from __future__ import annotations

import numpy as np

from scara_fault import ScaraArm


def scara_mjcf(l1=1.0, l2=0.8, m1=1.0, m2=0.8, m3=0.5, g=9.8, dt=1e-3, integrator="RK4") -> str:
    """MJCF text: two uniform rods about vertical hinges, a point mass on a downward slide."""
    eps = 1e-9  # MuJoCo needs positive inertia; a rod's axial and a point's inertia are ~0
    i1 = m1 * l1**2 / 12.0
    i2 = m2 * l2**2 / 12.0
    return f"""
<mujoco model="scara_rrp">
  <option timestep="{dt}" integrator="{integrator}" gravity="0 0 {-g}"/>
  <worldbody>
    <body name="link1">
      <joint name="q1" type="hinge" axis="0 0 1"/>
      <inertial pos="{l1 / 2} 0 0" mass="{m1}" diaginertia="{eps} {i1} {i1}"/>
      <body name="link2" pos="{l1} 0 0">
        <joint name="q2" type="hinge" axis="0 0 1"/>
        <inertial pos="{l2 / 2} 0 0" mass="{m2}" diaginertia="{eps} {i2} {i2}"/>
        <body name="link3" pos="{l2} 0 0">
          <joint name="q3" type="slide" axis="0 0 -1"/>
          <inertial pos="0 0 0" mass="{m3}" diaginertia="{eps} {eps} {eps}"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="q1"/><motor joint="q2"/><motor joint="q3"/>
  </actuator>
</mujoco>
"""


def check_against_kernel(model, data, samples: int = 200, seed: int = 0) -> float:
    """Largest relative difference of M(q) and V + G between MuJoCo and the kernel."""
    import mujoco

    arm = ScaraArm()
    rng = np.random.default_rng(seed)
    worst = 0.0
    full = np.zeros((3, 3))
    for _ in range(samples):
        q = rng.uniform([-np.pi, -np.pi, 0.0], [np.pi, np.pi, 0.6])
        qd = rng.uniform(-3.0, 3.0, 3)
        data.qpos[:] = q
        data.qvel[:] = qd
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, full)
        m = arm.mass_matrix(q)
        bias = arm.coriolis(q, qd) + arm.gravity(q)
        worst = max(worst, np.max(np.abs(full - m)) / np.max(np.abs(m)))
        worst = max(worst, np.max(np.abs(data.qfrc_bias - bias)) / max(np.max(np.abs(bias)), 1.0))
    return worst
