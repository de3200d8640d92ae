//! Chipmunk 7's `cpSpaceStep` restricted to the drone2d scene: three rigid
//! bodies (frame, left motor, right motor) welded by six pivot joints and
//! solved with 10 sequential-impulse iterations and warm starting.
//!
//! Every expression keeps the reference's operation order (left-associative,
//! no fused multiply-add) because the port must match the recorded
//! trajectories bit for bit; rewriting `a + (b - a) * c` or hoisting a common
//! factor changes the last bits and the check in [`super::reference`] fails.
//! Plain f64, no allocation, no I/O.

/// Index of the frame body; forces act only on it.
pub const FRAME: usize = 0;
/// Index of the left (rear) motor body.
pub const LEFT: usize = 1;
/// Index of the right (front) motor body.
pub const RIGHT: usize = 2;

/// Physics step length [s].
pub const DT: f64 = 1.0 / 60.0;
/// Gravity [px/s²], pointing down (−y).
pub const GRAVITY: f64 = -1000.0;
/// Solver iterations per step.
pub const ITERATIONS: usize = 10;
/// Motor arm: distance from the frame centre to a motor centre [px].
pub const ARM: f64 = 40.0;

/// Nominal masses (frame, left, right).
pub const MASSES: [f64; 3] = [0.2, 0.4, 0.4];
/// Nominal moments of inertia (frame 100×10 box, motors 20×20 boxes).
pub const MOMENTS: [f64; 3] = [
    0.2 * (100.0 * 100.0 + 10.0 * 10.0) / 12.0,
    0.4 * (20.0 * 20.0 + 20.0 * 20.0) / 12.0,
    0.4 * (20.0 * 20.0 + 20.0 * 20.0) / 12.0,
];

/// Joint table: (motor body, anchor on motor, anchor on frame), solver order.
const JOINTS: [(usize, [f64; 2], [f64; 2]); 6] = [
    (LEFT, [-7.0, 0.0], [-47.0, 0.0]),
    (LEFT, [0.0, 0.0], [-40.0, 0.0]),
    (LEFT, [7.0, 0.0], [-33.0, 0.0]),
    (RIGHT, [-7.0, 0.0], [33.0, 0.0]),
    (RIGHT, [0.0, 0.0], [40.0, 0.0]),
    (RIGHT, [7.0, 0.0], [47.0, 0.0]),
];

/// One rigid body. Units: px, px/s, rad, rad/s.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Body {
    /// Position of the centre of gravity [px].
    pub p: [f64; 2],
    /// Angle [rad], counter-clockwise positive, never wrapped.
    pub a: f64,
    /// Linear velocity [px/s].
    pub v: [f64; 2],
    /// Angular velocity [rad/s].
    pub w: f64,
    /// Force accumulated for the next step.
    pub f: [f64; 2],
    /// Torque accumulated for the next step.
    pub t: f64,
    /// Cached cos(a).
    c: f64,
    /// Cached sin(a).
    s: f64,
    /// Inverse mass.
    pub m_inv: f64,
    /// Inverse moment of inertia.
    pub i_inv: f64,
}

impl Body {
    fn new(mass: f64, moment: f64) -> Self {
        Body {
            c: 1.0,
            m_inv: 1.0 / mass,
            i_inv: 1.0 / moment,
            ..Default::default()
        }
    }

    /// Sets the position as `cpBodySetPosition` does (cog at the origin).
    pub fn set_position(&mut self, x: f64, y: f64) {
        let (ox, oy) = self.rot(0.0, 0.0);
        self.p = [ox + x, oy + y];
    }

    /// Sets the angle and refreshes the cached rotation.
    pub fn set_angle(&mut self, a: f64) {
        self.a = a;
        self.c = a.cos();
        self.s = a.sin();
    }

    /// The state row `[x, y, θ, vx, vy, ω]` as the reference files record it.
    pub fn row(&self) -> [f64; 6] {
        [self.p[0], self.p[1], self.a, self.v[0], self.v[1], self.w]
    }

    #[inline(always)]
    fn rot(&self, x: f64, y: f64) -> (f64, f64) {
        (self.c * x + (-self.s) * y, self.s * x + self.c * y)
    }

    #[inline(always)]
    fn world_point(&self, x: f64, y: f64) -> (f64, f64) {
        let (rx, ry) = self.rot(x, y);
        (rx + self.p[0], ry + self.p[1])
    }

    /// Adds a world-frame force at a world point (`cpBodyApplyForceAtWorldPoint`).
    pub fn apply_force_at_world_point(&mut self, f: [f64; 2], point: [f64; 2]) {
        self.f = [self.f[0] + f[0], self.f[1] + f[1]];
        let (ox, oy) = self.world_point(0.0, 0.0);
        let r = [point[0] - ox, point[1] - oy];
        self.t += r[0] * f[1] - r[1] * f[0];
    }

    /// Adds a body-frame force at a body-frame point (`cpBodyApplyForceAtLocalPoint`).
    pub fn apply_force_at_local_point(&mut self, f: [f64; 2], point: [f64; 2]) {
        let (fx, fy) = self.rot(f[0], f[1]);
        let (px, py) = self.world_point(point[0], point[1]);
        self.apply_force_at_world_point([fx, fy], [px, py]);
    }

    #[inline(always)]
    fn apply_impulse(&mut self, j: [f64; 2], r: [f64; 2]) {
        self.v = [self.v[0] + j[0] * self.m_inv, self.v[1] + j[1] * self.m_inv];
        self.w += self.i_inv * (r[0] * j[1] - r[1] * j[0]);
    }
}

/// A pivot joint between a motor (body A) and the frame (body B).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Joint {
    r1: [f64; 2],
    r2: [f64; 2],
    k: [f64; 4],
    bias: [f64; 2],
    j_acc: [f64; 2],
}

/// The three-body drone and its solver state (a "space" in Chipmunk terms).
#[derive(Clone, Debug, PartialEq)]
pub struct Drone {
    /// Bodies, indexed by [`FRAME`], [`LEFT`], [`RIGHT`].
    pub bodies: [Body; 3],
    joints: [Joint; 6],
    prev_dt: f64,
}

impl Drone {
    /// A fresh world: bodies at rest at the origin, no warm-start history.
    /// `mass_scale` and `inertia_scale` multiply every body's mass and moment
    /// (1.0 is the reference drone, and bit-exact).
    pub fn new(mass_scale: f64, inertia_scale: f64) -> Self {
        let mut bodies = [Body::default(); 3];
        for (i, b) in bodies.iter_mut().enumerate() {
            *b = Body::new(MASSES[i] * mass_scale, MOMENTS[i] * inertia_scale);
        }
        Drone {
            bodies,
            joints: [Joint::default(); 6],
            prev_dt: 0.0,
        }
    }

    /// Places the assembly as the env's reset does: frame at (x, y) with
    /// angle θ, the motors at ±[`ARM`] along the body x axis.
    pub fn place(&mut self, x: f64, y: f64, theta: f64) {
        let left = theta + std::f64::consts::PI;
        let pos = [
            (x, y),
            (left.cos() * ARM + x, left.sin() * ARM + y),
            (theta.cos() * ARM + x, theta.sin() * ARM + y),
        ];
        for (b, (px, py)) in self.bodies.iter_mut().zip(pos) {
            b.set_position(px, py);
            b.set_angle(theta);
            b.v = [0.0, 0.0];
            b.w = 0.0;
        }
    }

    /// The frame body, whose state the observations use.
    pub fn frame(&self) -> &Body {
        &self.bodies[FRAME]
    }

    /// Mutable frame body, for applying forces.
    pub fn frame_mut(&mut self) -> &mut Body {
        &mut self.bodies[FRAME]
    }

    /// The 3 × 6 state rows (frame, left, right).
    pub fn rows(&self) -> [[f64; 6]; 3] {
        [
            self.bodies[0].row(),
            self.bodies[1].row(),
            self.bodies[2].row(),
        ]
    }

    /// One physics step of `dt` seconds; forces accumulated on the bodies act
    /// for this step only.
    pub fn step(&mut self, dt: f64) {
        // 1. Positions, with the velocity from before this step's forces.
        for b in &mut self.bodies {
            b.p = [b.p[0] + (b.v[0] + 0.0) * dt, b.p[1] + (b.v[1] + 0.0) * dt];
            b.set_angle(b.a + (b.w + 0.0) * dt);
        }

        // 2. Joint pre-step.
        let bias_factor = -(1.0 - 0.0f64.powf(dt)) / dt;
        let frame = self.bodies[FRAME];
        for (joint, &(ia, anchor_a, anchor_b)) in self.joints.iter_mut().zip(JOINTS.iter()) {
            let a = &self.bodies[ia];
            let b = &frame;
            let (r1x, r1y) = a.rot(anchor_a[0], anchor_a[1]);
            let (r2x, r2y) = b.rot(anchor_b[0], anchor_b[1]);
            let m_sum = a.m_inv + b.m_inv;
            let (mut k11, mut k12, mut k21, mut k22) = (m_sum, 0.0, 0.0, m_sum);
            for (rx, ry, i_inv) in [(r1x, r1y, a.i_inv), (r2x, r2y, b.i_inv)] {
                let xsq = rx * rx * i_inv;
                let ysq = ry * ry * i_inv;
                let nxy = -rx * ry * i_inv;
                k11 += ysq;
                k12 += nxy;
                k21 += nxy;
                k22 += xsq;
            }
            let det_inv = 1.0 / (k11 * k22 - k12 * k21);
            joint.k = [k22 * det_inv, -k12 * det_inv, -k21 * det_inv, k11 * det_inv];
            joint.r1 = [r1x, r1y];
            joint.r2 = [r2x, r2y];
            let delta = [
                (b.p[0] + r2x) - (a.p[0] + r1x),
                (b.p[1] + r2y) - (a.p[1] + r1y),
            ];
            joint.bias = [delta[0] * bias_factor, delta[1] * bias_factor];
        }

        // 3. Velocities; forces are consumed.
        for b in &mut self.bodies {
            b.v = [
                b.v[0] * 1.0 + (0.0 + b.f[0] * b.m_inv) * dt,
                b.v[1] * 1.0 + (GRAVITY + b.f[1] * b.m_inv) * dt,
            ];
            b.w = b.w * 1.0 + b.t * b.i_inv * dt;
            b.f = [0.0, 0.0];
            b.t = 0.0;
        }

        // 4. Warm start from the previous step's accumulated impulses.
        let coef = if self.prev_dt == 0.0 {
            0.0
        } else {
            dt / self.prev_dt
        };
        for (ji, &(ia, _, _)) in JOINTS.iter().enumerate() {
            let joint = self.joints[ji];
            let j = [joint.j_acc[0] * coef, joint.j_acc[1] * coef];
            self.apply_pair(ia, joint.r1, joint.r2, j);
        }

        // 5. Sequential impulses.
        for _ in 0..ITERATIONS {
            for (ji, &(ia, _, _)) in JOINTS.iter().enumerate() {
                let joint = self.joints[ji];
                let a = &self.bodies[ia];
                let b = &self.bodies[FRAME];
                let (r1, r2) = (joint.r1, joint.r2);
                let v1 = [a.v[0] + -r1[1] * a.w, a.v[1] + r1[0] * a.w];
                let v2 = [b.v[0] + -r2[1] * b.w, b.v[1] + r2[0] * b.w];
                let vr = [v2[0] - v1[0], v2[1] - v1[1]];
                let e = [joint.bias[0] - vr[0], joint.bias[1] - vr[1]];
                let k = joint.k;
                let j = [e[0] * k[0] + e[1] * k[1], e[0] * k[2] + e[1] * k[3]];
                let old = joint.j_acc;
                let acc = [old[0] + j[0], old[1] + j[1]];
                self.joints[ji].j_acc = acc;
                let d = [acc[0] - old[0], acc[1] - old[1]];
                self.apply_pair(ia, r1, r2, d);
            }
        }

        // 6.
        self.prev_dt = dt;
    }

    #[inline(always)]
    fn apply_pair(&mut self, ia: usize, r1: [f64; 2], r2: [f64; 2], j: [f64; 2]) {
        self.bodies[ia].apply_impulse([-j[0], -j[1]], r1);
        self.bodies[FRAME].apply_impulse(j, r2);
    }
}
