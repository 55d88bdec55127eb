//! Mass properties of MuJoCo's primitive geoms, so that rapier bodies get the
//! masses and inertias MuJoCo's compiler derives with `inertiafromgeom`
//! (uniform density, 1000 kg/m^3 unless a model says otherwise).
//!
//! Planar models live in MuJoCo's x-z plane and rotate about its y axis; in
//! rapier2d that plane is x-y and the rotation axis is z. [`Planar`] sums geoms
//! into one body's (mass, centre of mass, inertia about the out-of-plane axis).

/// MuJoCo's default geom density.
pub const DENSITY: f64 = 1000.0;

/// Mass and principal inertias of a solid capsule (a cylinder of `length`
/// between the two sphere centres, plus two hemispheres of `radius`):
/// `(mass, transverse inertia about the centre, axial inertia)`.
pub fn capsule(radius: f64, length: f64, density: f64) -> (f64, f64, f64) {
    use std::f64::consts::PI;
    let (r, h) = (radius, length);
    let cylinder_mass = density * PI * r * r * h;
    let sphere_mass = density * 4.0 / 3.0 * PI * r * r * r;
    let cylinder_transverse = cylinder_mass * (3.0 * r * r + h * h) / 12.0;
    // Each hemisphere's inertia about the capsule centre: its own (2/5 m r^2
    // about the flat face, moved to its centroid at 3r/8) moved out by h/2 + 3r/8.
    let hemispheres_transverse =
        sphere_mass * (2.0 * r * r / 5.0 + h * h / 4.0 + 3.0 * h * r / 8.0);
    let axial = cylinder_mass * r * r / 2.0 + sphere_mass * 2.0 * r * r / 5.0;
    (
        cylinder_mass + sphere_mass,
        cylinder_transverse + hemispheres_transverse,
        axial,
    )
}

/// Mass and inertia of a solid sphere: `(mass, inertia about any axis)`.
pub fn sphere(radius: f64, density: f64) -> (f64, f64) {
    let mass = density * 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3);
    (mass, 0.4 * mass * radius * radius)
}

/// A body's planar mass properties, accumulated geom by geom (parallel-axis
/// theorem). Coordinates are MuJoCo's (x forward, z up) in the body frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Planar {
    pub mass: f64,
    /// Centre of mass (x, z).
    pub com: [f64; 2],
    /// Inertia about the out-of-plane axis through `com`.
    pub inertia: f64,
}

impl Planar {
    /// Add a point-like part of `mass` and own inertia `inertia` at `at`.
    pub fn add(mut self, mass: f64, at: [f64; 2], inertia: f64) -> Self {
        let total = self.mass + mass;
        let com = [
            (self.com[0] * self.mass + at[0] * mass) / total,
            (self.com[1] * self.mass + at[1] * mass) / total,
        ];
        let d2 = |p: [f64; 2]| (p[0] - com[0]).powi(2) + (p[1] - com[1]).powi(2);
        self.inertia = self.inertia + self.mass * d2(self.com) + inertia + mass * d2(at);
        self.mass = total;
        self.com = com;
        self
    }

    /// Add a capsule from `from` to `to` (MuJoCo's `fromto`) of `radius`.
    pub fn capsule(self, from: [f64; 2], to: [f64; 2], radius: f64, density: f64) -> Self {
        let length = ((to[0] - from[0]).powi(2) + (to[1] - from[1]).powi(2)).sqrt();
        let (mass, transverse, _) = capsule(radius, length, density);
        let centre = [(from[0] + to[0]) / 2.0, (from[1] + to[1]) / 2.0];
        self.add(mass, centre, transverse)
    }

    /// Add a sphere of `radius` centred at `at`.
    pub fn sphere(self, at: [f64; 2], radius: f64, density: f64) -> Self {
        let (mass, inertia) = sphere(radius, density);
        self.add(mass, at, inertia)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capsule_of_zero_length_is_a_sphere() {
        let (m, it, ia) = capsule(0.1, 0.0, DENSITY);
        let (ms, is) = sphere(0.1, DENSITY);
        assert!((m - ms).abs() < 1e-12 && (it - is).abs() < 1e-12 && (ia - is).abs() < 1e-12);
    }

    #[test]
    fn thin_capsule_tends_to_a_rod() {
        // m L^2 / 12 for a thin rod.
        let (m, it, _) = capsule(1e-4, 1.0, DENSITY);
        assert!((it - m / 12.0).abs() / (m / 12.0) < 1e-3);
    }

    #[test]
    fn parallel_axis_of_two_equal_points() {
        let p = Planar::default()
            .add(1.0, [-1.0, 0.0], 0.0)
            .add(1.0, [1.0, 0.0], 0.0);
        assert_eq!(p.mass, 2.0);
        assert_eq!(p.com, [0.0, 0.0]);
        assert!((p.inertia - 2.0).abs() < 1e-12);
    }
}
