//! MuJoCo's soft constraints (`solref`, `solimp`, contact margins): the math
//! shared by the planar bodies (rapier2d) and the ant (rapier3d), both as
//! the targets and motor settings rapier's rigid solver takes (joint motors,
//! a contact hook) and as MuJoCo's own constraint problem ([`ConstraintRows`]),
//! which a body makes from its Jacobians and solves itself.

use rapier3d::na::{Cholesky, DMatrix, DVector, Dyn};

/// A contact separation far enough that rapier's rigid contact does not bind
/// within a step.
const CONTACT_FREE: f32 = 1.0;

/// A MuJoCo floor contact: the pair's solref/solimp and margin (MuJoCo's
/// contact acts from `margin` apart, its distance counted from there).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MujocoContact {
    pub soft: MujocoSoft,
    pub margin: f32,
    /// The contacts found and solved as MuJoCo does, with its pyramidal
    /// friction cone (its default, `cone="pyramidal"`, `impratio` 1, as in
    /// all four locomotion models; regularisers from
    /// [`MujocoSoft::pyramid_edge_regulariser`]), and applied to the bodies
    /// as forces: soft friction, a normal as soft as MuJoCo's for each
    /// geom's friction, and the rebound of a compressed contact, none of
    /// which rapier's rigid contact can give. `false`: rapier's contact with
    /// the separation of [`MujocoSoft::contact_dist`] (the normal mixed by
    /// the impedance d alone, no rebound) and rigid Coulomb friction.
    pub pyramid: bool,
}

impl MujocoContact {
    /// solimp's (dmin, dmax, width) and the margin; solref and solimp's
    /// mid and power MuJoCo's defaults.
    pub fn new([dmin, dmax, width]: [f32; 3], margin: f32) -> Self {
        let mut soft = MujocoSoft::default();
        soft.solimp[..3].copy_from_slice(&[dmin, dmax, width]);
        MujocoContact {
            soft,
            margin,
            pyramid: false,
        }
    }

    /// The same contact solved as MuJoCo's pyramidal cone (see [`Self::pyramid`]).
    pub fn pyramidal(self) -> Self {
        MujocoContact {
            pyramid: true,
            ..self
        }
    }
}

impl Default for MujocoContact {
    /// MuJoCo's defaults (walker2d_v5.xml keeps them).
    fn default() -> Self {
        MujocoContact {
            soft: MujocoSoft::default(),
            margin: 0.0,
            pyramid: false,
        }
    }
}

/// MuJoCo's soft constraint (`solref` = (timeconst, dampratio), `solimp` =
/// (dmin, dmax, width, mid, power)), as joint limits ([`Self::motor`]) and
/// floor contacts ([`Self::contact_dist`]) use it. For one active limit MuJoCo's solver
/// gives the constrained acceleration `(1 - d) a_free + d a_ref`, with
/// `a_ref = -b v - k d r` (r the signed distance past the limit, v its rate,
/// `b = 2 / (dmax timeconst)`, `k = 1 / (dmax timeconst dampratio)^2`) and the
/// impedance d(|r|) rising from dmin to dmax over `width`. A rapier spring
/// cannot say this: its softness mixes the free *velocity* with the target,
/// so it either lets through MuJoCo's 5 % of the free acceleration or keeps
/// MuJoCo's 80 % of the velocity per 2 ms step, never both. A joint motor
/// can: its target velocity `v + h a_ref` and a mixing weight d (an
/// acceleration-based motor of damping `d / ((1 - d) h)`) are set before
/// every pipeline step while the joint is past its limit (one-sided only in
/// that it acts only there).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MujocoSoft {
    pub timeconst: f32,
    pub dampratio: f32,
    pub solimp: [f32; 5],
}

impl Default for MujocoSoft {
    /// MuJoCo's defaults, which walker2d_v5.xml and hopper_v5.xml keep for
    /// their joint limits.
    fn default() -> Self {
        MujocoSoft {
            timeconst: 0.02,
            dampratio: 1.0,
            solimp: [0.9, 0.95, 0.001, 0.5, 2.0],
        }
    }
}

impl MujocoSoft {
    /// a_ref's damping and stiffness, `b = 2 / (dmax timeconst)` and
    /// `k = 1 / (dmax timeconst dampratio)^2`.
    fn reference_gains(&self) -> (f32, f32) {
        let dmax = self.solimp[1];
        let b = 2.0 / (dmax * self.timeconst);
        let k = 1.0 / (dmax * self.timeconst * self.dampratio).powi(2);
        (b, k)
    }

    /// The reference acceleration a_ref = -b v - k d r of a row at signed
    /// distance `r` from its constraint (< 0: past it) moving at `v`, with d
    /// the impedance at `-r`.
    pub fn reference(&self, r: f32, v: f32) -> f32 {
        let (b, k) = self.reference_gains();
        -b * v - k * self.impedance((-r).max(0.0)) * r
    }

    /// MuJoCo's regulariser R = (1 - d) / d w of a row `depth` past its
    /// constraint, w its approximate inverse inertia (`diagApprox`: a dof's
    /// or a body's `invweight0`, times the pyramid's factor for a contact).
    pub fn regulariser(&self, depth: f32, w: f32) -> f32 {
        let d = self.impedance(depth);
        (1.0 - d) / d * w
    }

    /// The impedance d at distance `depth` (>= 0) past the limit.
    pub fn impedance(&self, depth: f32) -> f32 {
        let [dmin, dmax, width, mid, power] = self.solimp;
        let x = depth / width;
        if x >= 1.0 || width <= 0.0 {
            return dmax;
        }
        let y = if x <= mid {
            x.powf(power) / mid.powf(power - 1.0)
        } else {
            1.0 - (1.0 - x).powf(power) / (1.0 - mid).powf(power - 1.0)
        };
        dmin + y * (dmax - dmin)
    }

    /// The limit's motor for one step of `h` seconds, `None` where MuJoCo's
    /// limit exerts no force: a joint at `q` moving at `v` past `limit`
    /// (`upper`: past the top of its range), whose free acceleration is
    /// about `a_free` and whose inverse inertia at `qpos0` is `invweight0`
    /// (MuJoCo's `dof_invweight0`, which scales its regulariser
    /// R = (1 - d) / d invweight0). Returns (target velocity `v + h a_ref`,
    /// the force-based motor damping 1 / (h R)): rapier then mixes the free
    /// velocity and the target as A / (A + R), MuJoCo's weights.
    pub fn motor(
        &self,
        [q, v]: [f32; 2],
        a_free: f32,
        limit: f32,
        upper: bool,
        invweight0: f32,
        h: f32,
    ) -> Option<(f32, f32)> {
        // The constraint coordinate grows into the range.
        let n = if upper { -1.0 } else { 1.0 };
        let r = n * (q - limit);
        if r >= 0.0 {
            return None;
        }
        let a_ref = self.reference(r, n * v);
        // A limit only pushes: none where the joint already heads into its
        // range faster than the reference asks.
        if n * a_free >= a_ref {
            return None;
        }
        let regulariser = self.regulariser(-r, invweight0);
        Some((v + n * h * a_ref, 1.0 / (h * regulariser)))
    }

    /// [`Self::motor`] for a model MuJoCo integrates by RK4 (ant.xml): the
    /// limit's own equation followed through the step instead of its
    /// reference acceleration taken at the start. A limit is stiff against an
    /// 0.01 s step (its time constant 0.02 s), so the two differ: the ant's
    /// ankles, which start 0.52 rad outside their range, leave it at 9.6 rad/s
    /// under RK4 (the exact solution's 9.64) and at 12.6 under Euler; and
    /// RK4's stages feel a limit that the joint reaches within the step. The
    /// joint's constraint coordinate r (its rate u) obeys
    /// `u' = a_free + d(r) max(0, a_ref - a_free)` while r < 0 (MuJoCo's
    /// mixture for one active limit, gated as its force only pushes), and
    /// `u' = a_free` inside the range, here integrated by `substeps` RK4 steps
    /// to the velocity `v_h` reached after `h`. `None` where the limit does
    /// not act within the step; else the motor gets the target that makes
    /// rapier's mixture `(1 - d) (v + h a_free) + d target` equal `v_h` and
    /// the damping 1 / (h R) of [`Self::motor`], d taken at the start.
    #[allow(clippy::too_many_arguments)]
    pub fn motor_integrated(
        &self,
        [q, v]: [f32; 2],
        a_free: f32,
        limit: f32,
        upper: bool,
        invweight0: f32,
        h: f32,
        substeps: usize,
    ) -> Option<(f32, f32)> {
        let n = if upper { -1.0 } else { 1.0 };
        let r0 = n * (q - limit);
        let u_h = self.integrate(r0, n * v, n * a_free, h, substeps)?;
        let d = self.impedance((-r0).max(0.0));
        let regulariser = self.regulariser((-r0).max(0.0), invweight0);
        let target = (n * u_h - (1.0 - d) * (v + h * a_free)) / d;
        Some((target, 1.0 / (h * regulariser)))
    }

    /// A constraint coordinate r (> 0: clear, < 0: past the limit or inside
    /// the contact's margin) moving at u with free acceleration `af`,
    /// followed for `h` by `substeps` RK4 steps of
    /// `u' = af + d(r) max(0, a_ref - af)` (r < 0; `af` alone for r >= 0):
    /// the rate reached, `None` if the constraint never pushed.
    fn integrate(&self, r: f32, u: f32, af: f32, h: f32, substeps: usize) -> Option<f32> {
        let (b, k) = self.reference_gains();
        let mut acted = false;
        let mut accel = |r: f32, u: f32| -> f32 {
            if r >= 0.0 {
                return af;
            }
            let d = self.impedance(-r);
            let push = (-b * u - k * d * r - af).max(0.0);
            acted |= push > 0.0;
            af + d * push
        };
        let (mut r, mut u) = (r, u);
        let dt = h / substeps.max(1) as f32;
        for _ in 0..substeps.max(1) {
            let (k1r, k1u) = (u, accel(r, u));
            let (k2r, k2u) = (
                u + 0.5 * dt * k1u,
                accel(r + 0.5 * dt * k1r, u + 0.5 * dt * k1u),
            );
            let (k3r, k3u) = (
                u + 0.5 * dt * k2u,
                accel(r + 0.5 * dt * k2r, u + 0.5 * dt * k2u),
            );
            let (k4r, k4u) = (u + dt * k3u, accel(r + dt * k3r, u + dt * k3u));
            r += dt / 6.0 * (k1r + 2.0 * k2r + 2.0 * k3r + k4r);
            u += dt / 6.0 * (k1u + 2.0 * k2u + 2.0 * k3u + k4u);
        }
        acted.then_some(u)
    }

    /// MuJoCo's soft floor contact through rapier's rigid one: the
    /// separation to hand rapier's solver for a contact point `dist` past
    /// MuJoCo's margin (negative: inside it) approaching at normal velocity `vn` (< 0:
    /// closing), whose free normal acceleration is about `a_free` (gravity),
    /// for one step of `h` seconds. Rapier's contact lets a point close at
    /// most `dist / h` and stops it there within the step, rigidly; MuJoCo's
    /// accelerates it by (1 - d) a_free + d a_ref, a_ref = -b vn - k d dist,
    /// spreading a landing over its time constant (about 4 steps of 8 ms for
    /// the hopper at 1 m/s). So: no contact before the point is within the
    /// margin, then the separation that makes rapier's
    /// bound MuJoCo's velocity `vn + h a` (a negative separation, where
    /// MuJoCo pushes out, is corrected as rapier corrects penetration).
    pub fn contact_dist(&self, dist: f32, vn: f32, a_free: f32, h: f32) -> f32 {
        if dist >= 0.0 {
            return dist + CONTACT_FREE;
        }
        let d = self.impedance(-dist);
        let a_ref = self.reference(dist, vn);
        // A contact only pushes.
        if a_ref <= a_free {
            return CONTACT_FREE;
        }
        let target = vn + h * (d * a_ref + (1.0 - d) * a_free);
        -h * target
    }

    /// The regulariser of each of the 4 edges n +- mu t_j of MuJoCo's
    /// pyramidal cone (condim 3) for a contact `depth` inside the margin on
    /// a body of translational `invweight0` (MuJoCo's `body_invweight0`)
    /// with pair friction `mu`: (1 - d) / d invweight0 (1 + mu^2) 2 mu^2 /
    /// impratio (checked against `efc_R` of Hopper-v5 for mu 1, 2, 3 and
    /// impratio 1, 10). The four edges together act on the normal as one
    /// row with R / 4 and on each tangent as one with R / (2 mu^2): a
    /// high-friction geom (the hopper's foot, mu 2) has a normal 10 times
    /// softer than its impedance alone says, and friction is soft.
    pub fn pyramid_edge_regulariser(
        &self,
        depth: f32,
        invweight0: f32,
        mu: f32,
        impratio: f32,
    ) -> f32 {
        // MuJoCo's floor on friction coefficients (mjMINMU).
        let mu = mu.max(1e-5);
        self.regulariser(
            depth,
            invweight0 * (1.0 + mu * mu) * 2.0 * mu * mu / impratio,
        )
    }
}

/// Projected Gauss-Seidel sweeps at most, for MuJoCo's constraint forces.
const PGS_SWEEPS: usize = 200;

/// MuJoCo's constraint problem over a body's nv DoFs for one step: each
/// row's Jacobian, regulariser R and right-hand side a_ref - a_free, with
/// the reference a_ref = -b (J v) - k d r of [`MujocoSoft::reference`] and
/// the free acceleration a_free = J qacc_smooth. [`Self::solve`] finds the
/// row forces f >= 0 minimising 1/2 f'(A + R) f + f'(a_free - a_ref),
/// A = J M^-1 J' (MuJoCo's primal problem).
pub struct ConstraintRows<'a> {
    qvel: &'a DVector<f64>,
    qacc: &'a DVector<f64>,
    /// Every row's Jacobian, nv numbers each, one after the other.
    jac: Vec<f64>,
    reg: Vec<f64>,
    rhs: Vec<f64>,
}

impl<'a> ConstraintRows<'a> {
    /// No rows yet, at generalized velocity `qvel` and `qacc_smooth`.
    pub fn new(qvel: &'a DVector<f64>, qacc: &'a DVector<f64>) -> Self {
        ConstraintRows {
            qvel,
            qacc,
            jac: Vec::new(),
            reg: Vec::new(),
            rhs: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.reg.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reg.is_empty()
    }

    /// One row: its Jacobian `j` (nv numbers), its signed distance `r`
    /// (< 0: past the constraint), its softness and regulariser.
    pub fn push(
        &mut self,
        j: impl IntoIterator<Item = f64>,
        r: f32,
        soft: &MujocoSoft,
        regulariser: f32,
    ) {
        let start = self.jac.len();
        self.jac.extend(j);
        let j = &self.jac[start..];
        assert_eq!(j.len(), self.qvel.len(), "a row has one entry per DoF");
        let dot = |x: &DVector<f64>| j.iter().zip(x.iter()).map(|(a, b)| a * b).sum::<f64>();
        self.rhs
            .push(soft.reference(r, dot(self.qvel) as f32) as f64 - dot(self.qacc));
        self.reg.push(regulariser as f64);
    }

    /// A contact `r` from its surface as MuJoCo's pyramidal cone (condim
    /// 3): the four edges n + mu t1, n - mu t1, n + mu t2, n - mu t2 (rows
    /// of the contact point's velocity along the normal and the two
    /// tangents), each with [`MujocoSoft::pyramid_edge_regulariser`] at the
    /// geom's body's `invweight0`. A planar body passes a zero second
    /// tangent (MuJoCo's lateral one, which no planar DoF moves): two of
    /// its edges are then the normal alone, as in MuJoCo.
    /// [`pyramid_force`] reads the contact's force from the edges' forces.
    #[allow(clippy::too_many_arguments)]
    pub fn push_pyramid(
        &mut self,
        normal: &[f64],
        tangents: [&[f64]; 2],
        mu: f32,
        r: f32,
        invweight0: f32,
        soft: &MujocoSoft,
    ) {
        let regulariser = soft.pyramid_edge_regulariser(-r, invweight0, mu, 1.0);
        for t in tangents {
            for side in [1.0, -1.0] {
                let mu = side * mu as f64;
                let edge = normal.iter().zip(t).map(|(n, t)| n + mu * t);
                self.push(edge, r, soft, regulariser);
            }
        }
    }

    /// The rows' forces f >= 0 (in the order pushed), given the Cholesky
    /// factor of the mass matrix M.
    pub fn solve(&self, mass: &Cholesky<f64, Dyn>) -> DVector<f64> {
        let j = DMatrix::from_row_slice(self.len(), self.qvel.len(), &self.jac);
        let a = &j * mass.solve(&j.transpose());
        projected_gauss_seidel(&a, &self.reg, &self.rhs)
    }
}

/// A pyramid contact's force from its four edges' forces (in
/// [`ConstraintRows::push_pyramid`]'s order): along the normal, the first
/// tangent and the second.
pub fn pyramid_force(edges: &[f64], mu: f32) -> [f64; 3] {
    let mu = mu as f64;
    [
        edges[..4].iter().sum::<f64>(),
        mu * (edges[0] - edges[1]),
        mu * (edges[2] - edges[3]),
    ]
}

/// The f >= 0 minimising 1/2 f'(A + diag(reg)) f - f' rhs (MuJoCo's primal
/// problem over the constraint rows, rhs = a_ref - a_free), by projected
/// Gauss-Seidel: each f_i in turn set to its minimiser given the others and
/// clipped at 0, until no f_i moves by more than 1e-9 of the largest.
fn projected_gauss_seidel(a: &DMatrix<f64>, reg: &[f64], rhs: &[f64]) -> DVector<f64> {
    let m = rhs.len();
    let mut f = DVector::<f64>::zeros(m);
    for _ in 0..PGS_SWEEPS {
        let mut change = 0.0f64;
        for i in 0..m {
            let residual = (a.row(i) * &f)[0] + reg[i] * f[i] - rhs[i];
            let next = (f[i] - residual / (a[(i, i)] + reg[i])).max(0.0);
            change = change.max((next - f[i]).abs());
            f[i] = next;
        }
        if change <= 1e-9 * (1.0 + f.amax()) {
            break;
        }
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Projected Gauss-Seidel against the exact answer of a small problem:
    /// the active set whose equality solution satisfies the KKT conditions
    /// (f >= 0; gradient 0 where f > 0 and >= 0 where f = 0), found by
    /// trying all 2^m of them.
    #[test]
    fn projected_gauss_seidel_finds_the_constrained_minimum() {
        let mut rng = saferl_num::rng::Rng::new(3);
        for _ in 0..50 {
            let m = 5;
            let b = DMatrix::<f64>::from_fn(m, 3, |_, _| rng.normal());
            // Rank 3 (as pyramid edges' A is rank-deficient), R makes it definite.
            let a = &b * b.transpose();
            let reg: Vec<f64> = (0..m).map(|_| 0.05 + rng.uniform()).collect();
            let rhs: Vec<f64> = (0..m).map(|_| rng.normal()).collect();
            let h = &a + DMatrix::from_diagonal(&DVector::from_vec(reg.clone()));
            let rhs_v = DVector::from_vec(rhs.clone());
            let mut exact = None;
            for set in 0..(1u32 << m) {
                let on: Vec<usize> = (0..m).filter(|i| set >> i & 1 == 1).collect();
                let mut f = DVector::<f64>::zeros(m);
                if !on.is_empty() {
                    let sub = DMatrix::from_fn(on.len(), on.len(), |r, c| h[(on[r], on[c])]);
                    let r = DVector::from_fn(on.len(), |r, _| rhs_v[on[r]]);
                    let x = sub.lu().solve(&r).expect("definite");
                    for (k, i) in on.iter().enumerate() {
                        f[*i] = x[k];
                    }
                }
                let grad = &h * &f - &rhs_v;
                let kkt = (0..m).all(|i| f[i] >= -1e-12 && (f[i] > 1e-12 || grad[i] >= -1e-9));
                if kkt {
                    exact = Some(f);
                    break;
                }
            }
            let exact = exact.expect("a convex problem has a KKT point");
            let f = projected_gauss_seidel(&a, &reg, &rhs);
            assert!((&f - &exact).amax() < 1e-6, "{f} vs {exact}");
        }
    }

    /// Deep past a limit (d = dmax), with no free acceleration, the limit is
    /// a critically damped spring of rate omega = 1 / timeconst: from rest at
    /// r0 < 0, u(t) = -r0 omega^2 t e^(-omega t) until its force would pull,
    /// at t = 1 / omega (u = -r0 omega / e); then the joint coasts.
    #[test]
    fn an_integrated_limit_follows_the_closed_form() {
        let soft = MujocoSoft::default();
        let omega = 1.0 / soft.timeconst as f64;
        let (r0, w, d) = (-0.524f32, 0.99f32, soft.solimp[1]);
        for h in [0.005f32, 0.015, 0.05] {
            let (target, damping) = soft
                .motor_integrated([0.0, 0.0], 0.0, -r0, false, w, h, 64)
                .expect("pushes");
            // Rapier's mixture of the free velocity (0) and the target.
            let reached = d as f64 * target as f64;
            let t = (h as f64).min(1.0 / omega);
            let exact = -r0 as f64 * omega * omega * t * (-omega * t).exp();
            assert!(
                (reached - exact).abs() < 1e-3 * exact,
                "h {h}: {reached} vs {exact}"
            );
            let regulariser = (1.0 - d) / d * w;
            assert!((damping - 1.0 / (h * regulariser)).abs() < 1e-3 * damping);
        }
        // Euler's motor takes the reference at the start: 12.6 rad/s after
        // 0.01 s where the joint reaches its peak 9.64 at 0.02 s.
        let (target, _) = soft.motor([0.0, 0.0], 0.0, -r0, false, w, 0.01).unwrap();
        assert!(d * target > 12.0, "{target}");
    }

    #[test]
    fn an_integrated_limit_acts_only_where_it_pushes() {
        let soft = MujocoSoft::default();
        // Inside the range and not reaching the limit within the step.
        assert!(soft
            .motor_integrated([0.0, 1.0], 0.0, 0.5, true, 1.0, 0.01, 8)
            .is_none());
        // Past the limit but heading into the range faster than the
        // reference asks.
        assert!(soft
            .motor_integrated([0.51, -50.0], 0.0, 0.5, true, 1.0, 0.01, 8)
            .is_none());
        // Inside the range, reaching the limit within the step: caught.
        let (target, _) = soft
            .motor_integrated([0.49, 5.0], 0.0, 0.5, true, 1.0, 0.01, 8)
            .expect("reaches the limit");
        assert!(target < 5.0, "{target}");
    }
}
