//! The true plant of four arms in lanes: [`rk4_plant_lanes`], bit-identical lane by lane
//! to [`rk4_step`](crate::plant::rk4_step) with the closure [`Sim`](crate::Sim) uses.

use nalgebra::Vector3;

use super::{load3, F64x4, Lane, Vec3x4, V3};
use crate::faults::smooth_sign;
use crate::plant::{rk4, Accel, Dynamics, State};

/// Four arms' dynamics constants (lane `i` is arm `i`; [`Dynamics::gather`]).
pub type DynamicsX4 = Dynamics<F64x4>;

/// Four arms' plant inputs over one physics step: the held drive `tau_app - d` and the
/// unmodelled friction (zero in a lane without friction).
#[derive(Clone, Copy, Debug, Default)]
pub struct PlantX4 {
    /// The arms' dynamics constants.
    pub dynamics: DynamicsX4,
    /// Held drive per joint (applied torque minus disturbance).
    pub drive: Vec3x4,
    /// Viscous friction per joint.
    pub viscous: Vec3x4,
    /// Coulomb friction per joint.
    pub coulomb: Vec3x4,
    /// Lanes whose plant has friction (the others skip the term, as the scalar code does).
    pub friction: [bool; 4],
    /// Lanes whose component forces may be non-zero during the step: their forces come
    /// from the scalar callback of [`rk4_plant_lanes`] at every stage.
    pub component: [bool; 4],
}

/// The component forces of lane `i` at stage offset `s` (0, dt/2 or dt) and stage state
/// `(q, q')` (the scalar closure's `faults.component_force(t0 + s, q, q')`).
pub type ComponentForces<'a> = &'a dyn Fn(usize, f64, &Vector3<f64>, &Vector3<f64>) -> Vector3<f64>;

impl PlantX4 {
    /// Four arms' per-episode constants (dynamics, friction); the drive starts at zero
    /// and no lane is flagged for component forces ([`PlantX4::set_step`] sets both).
    pub(crate) fn gather(dynamics: [&Dynamics; 4], uncertainty: [&crate::scenario::Uncertainty; 4]) -> Self {
        let lane = |f: &dyn Fn(usize) -> f64| F64x4([0, 1, 2, 3].map(f));
        Self {
            dynamics: DynamicsX4::gather(dynamics),
            drive: [F64x4::default(); 3],
            viscous: [0, 1, 2].map(|j| lane(&|i| uncertainty[i].viscous[j])),
            coulomb: [0, 1, 2].map(|j| lane(&|i| uncertainty[i].coulomb[j])),
            friction: uncertainty.map(|u| u.has_friction()),
            component: [false; 4],
        }
    }

    /// One physics step's held drives and component-force flags.
    pub(crate) fn set_step(&mut self, drive: [Vector3<f64>; 4], component: [bool; 4]) {
        self.drive = [0, 1, 2].map(|j| F64x4([0, 1, 2, 3].map(|i| drive[i][j])));
        self.component = component;
    }
}

/// [`PlantX4`] in lane type `L`.
#[derive(Clone, Copy)]
struct Plant<L> {
    dynamics: Dynamics<L>,
    drive: V3<L>,
    viscous: V3<L>,
    coulomb: V3<L>,
    friction: [bool; 4],
    component: [bool; 4],
}

impl<L: Lane> Plant<L> {
    #[inline(always)]
    fn new(p: &PlantX4) -> Self {
        Self {
            dynamics: p.dynamics.load(),
            drive: load3(&p.drive),
            viscous: load3(&p.viscous),
            coulomb: load3(&p.coulomb),
            friction: p.friction,
            component: p.component,
        }
    }

    /// The acceleration at stage offset `s`: the drive minus the component forces and
    /// the friction (where the lane's plant has it), through the forward dynamics.
    #[inline(always)]
    fn accel(&self, q: &V3<L>, qd: &V3<L>, s: f64, forces: ComponentForces<'_>) -> V3<L> {
        let mut comp = [L::splat(0.0); 3];
        if self.component.iter().any(|&c| c) {
            // Out of the lanes and back inside this (AVX2) function: the scalar helper
            // sees plain arrays, so no lane intrinsic becomes a call there.
            let (qs, vs) = ([q[0].store(), q[1].store(), q[2].store()], [qd[0].store(), qd[1].store(), qd[2].store()]);
            let out = component_lanes(&self.component, &qs, &vs, s, forces);
            comp = [L::load(out[0]), L::load(out[1]), L::load(out[2])];
        }
        let mut tau = self.drive;
        for j in 0..3 {
            let v = qd[j];
            let fr = self.viscous[j] * v + self.coulomb[j] * smooth_sign(v);
            tau[j] = tau[j] - L::select(self.friction, comp[j] + fr, comp[j]);
        }
        self.dynamics.forward_dynamics3(q, qd, &tau)
    }
}

/// The plant and the scalar component forces: what [`rk4`] integrates in lanes.
struct Stage<'a, L> {
    plant: Plant<L>,
    forces: ComponentForces<'a>,
}

impl<L: Lane> Accel<L> for Stage<'_, L> {
    #[inline(always)]
    fn accel(&mut self, s: f64, q: &V3<L>, qd: &V3<L>) -> V3<L> {
        self.plant.accel(q, qd, s, self.forces)
    }
}

/// The scalar component forces of the flagged lanes (zero in the others, as the scalar
/// `component_force` of a set without active component faults), joint-major.
#[inline(never)]
fn component_lanes(
    flag: &[bool; 4],
    q: &[[f64; 4]; 3],
    qd: &[[f64; 4]; 3],
    s: f64,
    forces: ComponentForces<'_>,
) -> [[f64; 4]; 3] {
    let mut out = [[0.0; 4]; 3];
    for i in (0..4).filter(|&i| flag[i]) {
        let f = forces(i, s, &Vector3::new(q[0][i], q[1][i], q[2][i]), &Vector3::new(qd[0][i], qd[1][i], qd[2][i]));
        for j in 0..3 {
            out[j][i] = f[j];
        }
    }
    out
}

/// One RK4 step of four arms, each lane bit-identical to
/// [`rk4_step`](crate::plant::rk4_step) with `Sim`'s closure (component forces, plus
/// friction where the plant has it, subtracted from the drive; the component forces of
/// the lanes flagged in [`PlantX4::component`] from `forces`, scalar). End stops are the
/// caller's ([`apply_stops`](crate::plant::apply_stops) per lane). In lanes `L` (run it
/// through [`dispatch`](super::dispatch) for AVX2).
#[inline(always)]
pub fn rk4_plant_lanes<L: Lane>(p: &PlantX4, s: &[State; 4], dt: f64, forces: ComponentForces<'_>) -> [State; 4] {
    let mut stage = Stage { plant: Plant::<L>::new(p), forces };
    let (mut q, mut qd) = ([L::splat(0.0); 3], [L::splat(0.0); 3]);
    for j in 0..3 {
        q[j] = L::load([s[0].q[j], s[1].q[j], s[2].q[j], s[3].q[j]]);
        qd[j] = L::load([s[0].qd[j], s[1].qd[j], s[2].qd[j], s[3].qd[j]]);
    }
    let (qn, vn) = rk4(&q, &qd, dt, &mut stage);
    let (qn, vn) = ([qn[0].store(), qn[1].store(), qn[2].store()], [vn[0].store(), vn[1].store(), vn[2].store()]);
    [0, 1, 2, 3].map(|i| State {
        q: Vector3::new(qn[0][i], qn[1][i], qn[2][i]),
        qd: Vector3::new(vn[0][i], vn[1][i], vn[2][i]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lanes::{dispatch, LaneFn};

    /// [`rk4_plant_lanes`] at 1 ms in lanes `L`.
    struct Rk4<'a> {
        p: &'a PlantX4,
        s: &'a [State; 4],
        forces: ComponentForces<'a>,
    }

    impl LaneFn for Rk4<'_> {
        type Out = [State; 4];
        #[inline(always)]
        fn call<L: Lane>(self) -> [State; 4] {
            rk4_plant_lanes::<L>(self.p, self.s, 1e-3, self.forces)
        }
    }
    use crate::faults::{Fault, FaultKind, FaultSet};
    use crate::plant::{rk4_step, ArmParams};
    use crate::scenario::Uncertainty;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn lane_rk4_is_the_scalar_plant_step_bit_for_bit() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
        for round in 0..5000 {
            let arms = [0; 4].map(|_| ArmParams {
                m1: u(1.0, 3.0),
                m2: u(1.0, 3.0),
                m3: u(0.5, 2.0),
                l1: u(0.3, 0.7),
                l2: u(0.3, 0.7),
                ..ArmParams::default()
            });
            let dynamics = arms.map(|a| a.dynamics());
            let unc = [0; 4].map(|_| Uncertainty {
                viscous: Vector3::new(u(0.0, 0.5), u(0.0, 0.5), u(0.0, 2.0)),
                coulomb: Vector3::new(u(0.0, 0.3), u(0.0, 0.3), u(0.0, 1.0)),
                ..Uncertainty::default()
            });
            let friction = [0, 1, 2, 3].map(|i| (round + i) % 3 != 0);
            // Component faults (scalar forces inside the lane step) in some lanes.
            let component = [0, 1, 2, 3].map(|i| (round + i) % 2 == 0);
            let faults = [0, 1, 2, 3].map(|i| {
                if component[i] {
                    let kind = [FaultKind::Viscous, FaultKind::Coulomb][round % 2];
                    FaultSet::new(&[Fault::abrupt(kind, (round + i) % 3, u(0.5, 5.0), 0.0)]).unwrap()
                } else {
                    FaultSet::default()
                }
            });
            let states = [0; 4].map(|_| State {
                q: Vector3::new(u(-3.0, 3.0), u(-3.0, 3.0), u(0.0, 0.5)),
                // Exact zeros too: the signs of zero must agree.
                qd: Vector3::new(u(-5.0, 5.0), if round % 7 == 0 { 0.0 } else { u(-5.0, 5.0) }, u(-1.0, 1.0)),
            });
            let drive = [0; 4].map(|_| Vector3::new(u(-20.0, 20.0), u(-20.0, 20.0), u(-30.0, 30.0)));
            let lane = |f: &dyn Fn(usize) -> f64| F64x4([0, 1, 2, 3].map(f));
            let p = PlantX4 {
                dynamics: DynamicsX4::gather(dynamics.each_ref()),
                drive: [0, 1, 2].map(|j| lane(&|i| drive[i][j])),
                viscous: [0, 1, 2].map(|j| lane(&|i| unc[i].viscous[j])),
                coulomb: [0, 1, 2].map(|j| lane(&|i| unc[i].coulomb[j])),
                friction,
                component,
            };
            let forces = |i: usize, s: f64, q: &Vector3<f64>, qd: &Vector3<f64>| faults[i].component_force(s, q, qd);
            let got = dispatch(Rk4 { p: &p, s: &states, forces: &forces });
            let baseline = rk4_plant_lanes::<F64x4>(&p, &states, 1e-3, &forces);
            for i in 0..4 {
                // The closure of `Sim::physics_step`.
                let want = rk4_step(&states[i], 1e-3, |s, q, qd| {
                    let mut f = faults[i].component_force(s, q, qd);
                    if friction[i] {
                        f += unc[i].friction(qd);
                    }
                    dynamics[i].forward_dynamics(q, qd, &(drive[i] - f))
                });
                let bits = |s: &State| s.q.iter().chain(s.qd.iter()).map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got[i]), bits(&want), "round {round}, lane {i}");
                assert_eq!(bits(&baseline[i]), bits(&want), "round {round}, lane {i}, baseline build");
            }
        }
    }
}
