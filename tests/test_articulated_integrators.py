"""The articulated engine's integrators against their closed-form recurrences: a damped
hinge spring (one DoF, no gravity), float64.  ``"explicit"`` is M q̈ = f with the damping
explicit, ``"euler"`` MuJoCo's implicit joint damping (M + dt D) q̈ = f; both then update
q̇ first and q with the new q̇ (semi-implicit Euler)."""
import jax
import numpy as np
import pytest

from softmac_jax import articulated as art
from softmac_jax import articulated_build as ab

I_AXIS = 0.2  # kg m^2 about the hinge (through the COM)
DAMPING = 0.5  # N m s/rad
STIFFNESS = 3.0  # N m/rad
ARMATURE = 0.05  # kg m^2
DT = 1e-2
N_STEPS = 200
Q0, QD0 = 0.3, 1.0


def _model(integrator):
    body = ab.BodySpec(name="b", pos=(0.0, 0.0, 0.0), mass=1.0, inertia=(0.1, I_AXIS, 0.15),
                       joints=[ab.JointSpec(type="hinge", axis=(0.0, 1.0, 0.0), damping=DAMPING,
                                            stiffness=STIFFNESS, armature=ARMATURE)])
    return ab.build_model([body], gravity=(0.0, 0.0, 0.0), dt=DT, integrator=integrator)


def _recurrence(integrator):
    m = I_AXIS + ARMATURE
    q, qd, out = Q0, QD0, []
    for _ in range(N_STEPS):
        f = -STIFFNESS * q - DAMPING * qd
        qdd = f / m if integrator == "explicit" else f / (m + DT * DAMPING)
        qd = qd + DT * qdd
        q = q + DT * qd
        out.append((q, qd))
    return np.asarray(out)


@pytest.mark.parametrize("integrator", ["explicit", "euler"])
def test_damped_hinge_spring_follows_its_recurrence(integrator):
    model = _model(integrator)
    s0 = art.init_state(model, q=np.array([Q0]), qd=np.array([QD0]))
    _, traj = jax.jit(lambda s: art.rollout(model, s, n_steps=N_STEPS, observe=lambda st: (st.q, st.qd)))(s0)
    got = np.stack([np.asarray(traj[0])[:, 0], np.asarray(traj[1])[:, 0]], -1)
    np.testing.assert_allclose(got, _recurrence(integrator), rtol=1e-12, atol=1e-14)


def test_explicit_and_implicit_damping_differ_as_predicted():
    """The two recurrences differ by O(dt) per step here (dt D / M = 2 %): the test above
    tells them apart."""
    a, b = _recurrence("explicit"), _recurrence("euler")
    assert np.max(np.abs(a - b)) > 1e-3
