//! Chipmunk 7's `cpSpaceStep` restricted to the drone2d scene: three rigid
//! bodies (frame, left motor, right motor) welded by six pivot joints and
//! solved with 10 sequential-impulse iterations and warm starting.
//!
//! Every expression keeps the reference's operation order (left-associative,
//! no fused multiply-add) because the port must match the recorded
//! trajectories bit for bit; rewriting `a + (b - a) * c` or hoisting a common
//! factor changes the last bits and the check in [`super::reference`] fails.
//! Plain f64, no allocation, no I/O.
//!
//! # Lanes
//!
//! The solver is a chain of dependent operations (each joint's impulse reads
//! the frame velocity the previous joint wrote), so one world is bound by FP
//! latency. [`DroneLanes<L>`] holds `L` independent worlds in
//! structure-of-arrays form (`[f64; L]` per quantity) and steps them
//! together: the chains of different lanes overlap and LLVM vectorises across
//! lanes. Each lane performs exactly the scalar operations in the scalar
//! order (IEEE-754 lane-wise arithmetic; Rust never contracts into FMA), so a
//! lane is bit-identical to a lone world. `cos`/`sin` stay per-lane libm
//! calls. [`Drone`] is the one-lane case; there is no other implementation.
//!
//! On x86-64 the same kernel is also compiled with AVX2 and with AVX-512
//! enabled and picked at run time by CPU and lane count: wider registers,
//! same arithmetic (a test checks every build against the portable one).

// Lane loops index several arrays by the same lane.
#![allow(clippy::needless_range_loop)]

/// Index of the frame body; forces act only on it.
pub const FRAME: usize = 0;
/// Index of the left (rear) motor body.
pub const LEFT: usize = 1;
/// Index of the right (front) motor body.
pub const RIGHT: usize = 2;

/// Physics step length \[s\].
pub const DT: f64 = 1.0 / 60.0;
/// Gravity [px/s²], pointing down (−y).
pub const GRAVITY: f64 = -1000.0;
/// Solver iterations per step.
pub const ITERATIONS: usize = 10;
/// Motor arm: distance from the frame centre to a motor centre \[px\].
pub const ARM: f64 = 40.0;

/// Nominal masses (frame, left, right).
pub const MASSES: [f64; 3] = [0.2, 0.4, 0.4];
/// Nominal moments of inertia (frame 100×10 box, motors 20×20 boxes).
pub const MOMENTS: [f64; 3] = [
    0.2 * (100.0 * 100.0 + 10.0 * 10.0) / 12.0,
    0.4 * (20.0 * 20.0 + 20.0 * 20.0) / 12.0,
    0.4 * (20.0 * 20.0 + 20.0 * 20.0) / 12.0,
];

/// Chipmunk's joint bias factor `−(1 − 0^dt)/dt` at [`DT`] (error bias 0):
/// exactly −60.0, checked in the tests.
const BIAS_FACTOR_DT: f64 = -60.0;

/// Joint table: (motor body, anchor on motor, anchor on frame), solver order.
const JOINTS: [(usize, [f64; 2], [f64; 2]); 6] = [
    (LEFT, [-7.0, 0.0], [-47.0, 0.0]),
    (LEFT, [0.0, 0.0], [-40.0, 0.0]),
    (LEFT, [7.0, 0.0], [-33.0, 0.0]),
    (RIGHT, [-7.0, 0.0], [33.0, 0.0]),
    (RIGHT, [0.0, 0.0], [40.0, 0.0]),
    (RIGHT, [7.0, 0.0], [47.0, 0.0]),
];

/// A snapshot of one rigid body of one lane. Units: px, px/s, rad, rad/s.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Body {
    /// Position of the centre of gravity \[px\].
    pub p: [f64; 2],
    /// Angle \[rad\], counter-clockwise positive, never wrapped.
    pub a: f64,
    /// Linear velocity [px/s].
    pub v: [f64; 2],
    /// Angular velocity [rad/s].
    pub w: f64,
    /// Force accumulated for the next step (only the frame receives forces).
    pub f: [f64; 2],
    /// Torque accumulated for the next step.
    pub t: f64,
    /// Inverse mass.
    pub m_inv: f64,
    /// Inverse moment of inertia.
    pub i_inv: f64,
}

impl Body {
    /// The state row `[x, y, θ, vx, vy, ω]` as the reference files record it.
    pub fn row(&self) -> [f64; 6] {
        [self.p[0], self.p[1], self.a, self.v[0], self.v[1], self.w]
    }
}

/// `L` independent drone worlds ("spaces" in Chipmunk terms), stored by
/// quantity: `x[body][lane]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DroneLanes<const L: usize> {
    px: [[f64; L]; 3],
    py: [[f64; L]; 3],
    a: [[f64; L]; 3],
    /// Cached cos(a).
    c: [[f64; L]; 3],
    /// Cached sin(a).
    s: [[f64; L]; 3],
    vx: [[f64; L]; 3],
    vy: [[f64; L]; 3],
    w: [[f64; L]; 3],
    m_inv: [[f64; L]; 3],
    i_inv: [[f64; L]; 3],
    /// Frame force and torque accumulated for the next step; the motors
    /// never receive forces, so theirs are the constant 0.
    fx: [f64; L],
    fy: [f64; L],
    t: [f64; L],
    /// Accumulated joint impulses, kept across steps for warm starting.
    jx: [[f64; L]; 6],
    jy: [[f64; L]; 6],
    /// The previous step's dt per lane; 0 in a fresh world (no warm start).
    prev_dt: [f64; L],
}

/// The single drone world.
pub type Drone = DroneLanes<1>;

/// Applies `f(dst, src)` to every per-lane state array pair, so lane copies
/// cannot forget a field.
macro_rules! for_each_lane_field {
    ($dst:expr, $src:expr, $f:ident) => {{
        for b in 0..3 {
            $f!($dst.px[b], $src.px[b]);
            $f!($dst.py[b], $src.py[b]);
            $f!($dst.a[b], $src.a[b]);
            $f!($dst.c[b], $src.c[b]);
            $f!($dst.s[b], $src.s[b]);
            $f!($dst.vx[b], $src.vx[b]);
            $f!($dst.vy[b], $src.vy[b]);
            $f!($dst.w[b], $src.w[b]);
            $f!($dst.m_inv[b], $src.m_inv[b]);
            $f!($dst.i_inv[b], $src.i_inv[b]);
        }
        $f!($dst.fx, $src.fx);
        $f!($dst.fy, $src.fy);
        $f!($dst.t, $src.t);
        for j in 0..6 {
            $f!($dst.jx[j], $src.jx[j]);
            $f!($dst.jy[j], $src.jy[j]);
        }
        $f!($dst.prev_dt, $src.prev_dt);
    }};
}

/// Linear and angular velocity of one body over all lanes, held in locals
/// during the solve so the chain stays in registers.
#[derive(Clone, Copy)]
struct Vel<const L: usize> {
    x: [f64; L],
    y: [f64; L],
    w: [f64; L],
}

/// Per-step joint data (recomputed by every pre-step).
#[derive(Clone, Copy)]
struct JointLanes<const L: usize> {
    r1x: [f64; L],
    r1y: [f64; L],
    r2x: [f64; L],
    r2y: [f64; L],
    /// Inverse effective mass (k22, −k12, −k21, k11)/det; −k12 and −k21 are
    /// the same operations on the same values, so one array serves both.
    ka: [f64; L],
    kb: [f64; L],
    kd: [f64; L],
    bx: [f64; L],
    by: [f64; L],
}

impl<const L: usize> DroneLanes<L> {
    /// Number of lanes.
    pub const LANES: usize = L;

    /// `L` fresh worlds, all with the same mass and inertia scale.
    pub fn splat(mass_scale: f64, inertia_scale: f64) -> Self {
        let mut d = DroneLanes {
            px: [[0.0; L]; 3],
            py: [[0.0; L]; 3],
            a: [[0.0; L]; 3],
            c: [[1.0; L]; 3],
            s: [[0.0; L]; 3],
            vx: [[0.0; L]; 3],
            vy: [[0.0; L]; 3],
            w: [[0.0; L]; 3],
            m_inv: [[0.0; L]; 3],
            i_inv: [[0.0; L]; 3],
            fx: [0.0; L],
            fy: [0.0; L],
            t: [0.0; L],
            jx: [[0.0; L]; 6],
            jy: [[0.0; L]; 6],
            prev_dt: [0.0; L],
        };
        for lane in 0..L {
            d.reset_lane(lane, mass_scale, inertia_scale);
        }
        d
    }

    /// Makes `lane` a fresh world: bodies at rest at the origin, no forces,
    /// no warm-start history. `mass_scale` and `inertia_scale` multiply every
    /// body's mass and moment (1.0 is the reference drone, and bit-exact).
    pub fn reset_lane(&mut self, lane: usize, mass_scale: f64, inertia_scale: f64) {
        for b in 0..3 {
            self.px[b][lane] = 0.0;
            self.py[b][lane] = 0.0;
            self.a[b][lane] = 0.0;
            self.c[b][lane] = 1.0;
            self.s[b][lane] = 0.0;
            self.vx[b][lane] = 0.0;
            self.vy[b][lane] = 0.0;
            self.w[b][lane] = 0.0;
            self.m_inv[b][lane] = 1.0 / (MASSES[b] * mass_scale);
            self.i_inv[b][lane] = 1.0 / (MOMENTS[b] * inertia_scale);
        }
        self.fx[lane] = 0.0;
        self.fy[lane] = 0.0;
        self.t[lane] = 0.0;
        for j in 0..6 {
            self.jx[j][lane] = 0.0;
            self.jy[j][lane] = 0.0;
        }
        self.prev_dt[lane] = 0.0;
    }

    /// Places `lane`'s assembly as the env's reset does: frame at (x, y)
    /// \[px\] with angle θ \[rad\], the motors at ±[`ARM`] along the body x axis,
    /// all at rest.
    pub fn place_lane(&mut self, lane: usize, x: f64, y: f64, theta: f64) {
        let left = theta + std::f64::consts::PI;
        let pos = [
            (x, y),
            (left.cos() * ARM + x, left.sin() * ARM + y),
            (theta.cos() * ARM + x, theta.sin() * ARM + y),
        ];
        let (c, s) = (theta.cos(), theta.sin());
        for (b, (px, py)) in pos.into_iter().enumerate() {
            // `cpBodySetPosition`: the cog (origin) through the transform
            // that is current before the angle changes.
            let (ox, oy) = self.rot(b, lane, 0.0, 0.0);
            self.px[b][lane] = ox + px;
            self.py[b][lane] = oy + py;
            self.a[b][lane] = theta;
            self.c[b][lane] = c;
            self.s[b][lane] = s;
            self.vx[b][lane] = 0.0;
            self.vy[b][lane] = 0.0;
            self.w[b][lane] = 0.0;
        }
    }

    /// A snapshot of body `index` ([`FRAME`], [`LEFT`], [`RIGHT`]) of `lane`.
    pub fn lane_body(&self, lane: usize, index: usize) -> Body {
        let (f, t) = if index == FRAME {
            ([self.fx[lane], self.fy[lane]], self.t[lane])
        } else {
            ([0.0, 0.0], 0.0)
        };
        Body {
            p: [self.px[index][lane], self.py[index][lane]],
            a: self.a[index][lane],
            v: [self.vx[index][lane], self.vy[index][lane]],
            w: self.w[index][lane],
            f,
            t,
            m_inv: self.m_inv[index][lane],
            i_inv: self.i_inv[index][lane],
        }
    }

    /// The frame body of `lane`, whose state the observations use.
    pub fn lane_frame(&self, lane: usize) -> Body {
        self.lane_body(lane, FRAME)
    }

    /// The 3 × 6 state rows (frame, left, right) of `lane`.
    pub fn lane_rows(&self, lane: usize) -> [[f64; 6]; 3] {
        [
            self.lane_body(lane, FRAME).row(),
            self.lane_body(lane, LEFT).row(),
            self.lane_body(lane, RIGHT).row(),
        ]
    }

    /// A handle for applying forces to `lane`'s frame body.
    pub fn lane_frame_mut(&mut self, lane: usize) -> FrameMut<'_, L> {
        assert!(lane < L, "lane {lane} out of 0..{L}");
        FrameMut { drone: self, lane }
    }

    /// Copies lane `src_lane` of `src` (any width) into lane `lane` of self.
    pub fn copy_lane_from<const M: usize>(
        &mut self,
        lane: usize,
        src: &DroneLanes<M>,
        src_lane: usize,
    ) {
        macro_rules! copy {
            ($d:expr, $s:expr) => {
                $d[lane] = $s[src_lane]
            };
        }
        for_each_lane_field!(self, src, copy);
    }

    #[inline(always)]
    fn rot(&self, b: usize, lane: usize, x: f64, y: f64) -> (f64, f64) {
        let (c, s) = (self.c[b][lane], self.s[b][lane]);
        (c * x + (-s) * y, s * x + c * y)
    }

    /// One physics step of `dt` seconds in every lane; forces accumulated on
    /// the frames act for this step only.
    pub fn step(&mut self, dt: f64) {
        #[cfg(target_arch = "x86_64")]
        {
            // Measured: 512-bit registers pay off from 16 lanes on; below
            // that the AVX2 build is faster (scalar and 256-bit adds have the
            // shorter latency this chain is bound by).
            if L >= 16 && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F, checked just above.
                return unsafe { self.step_avx512(dt) };
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked just above.
                return unsafe { self.step_avx2(dt) };
            }
        }
        self.step_portable(dt)
    }

    /// [`Self::step`] for the baseline target (no run-time dispatch).
    fn step_portable(&mut self, dt: f64) {
        self.step_kernel(dt)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn step_avx2(&mut self, dt: f64) {
        self.step_kernel(dt)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn step_avx512(&mut self, dt: f64) {
        self.step_kernel(dt)
    }

    /// One physics step in the lanes where `mask` is set; the other lanes
    /// keep their state exactly (forces they have accumulated stay pending).
    ///
    /// A step costs about the same for one lane as for a register's worth,
    /// so few masked lanes are gathered into the narrowest world that holds
    /// them; otherwise every lane steps and the unmasked ones are restored.
    pub fn step_masked(&mut self, dt: f64, mask: &[bool; L]) {
        let mut lanes = [0usize; L];
        let mut n = 0;
        for (lane, &m) in mask.iter().enumerate() {
            if m {
                lanes[n] = lane;
                n += 1;
            }
        }
        let lanes = &lanes[..n];
        match n {
            0 => {}
            _ if n == L => self.step(dt),
            1 if L > 1 => self.step_gathered::<1>(dt, lanes),
            2 if L > 2 => self.step_gathered::<2>(dt, lanes),
            3 | 4 if L > 4 => self.step_gathered::<4>(dt, lanes),
            5..=8 if L > 8 => self.step_gathered::<8>(dt, lanes),
            _ => {
                let saved = self.clone();
                self.step(dt);
                for (lane, &m) in mask.iter().enumerate() {
                    if !m {
                        self.copy_lane_from(lane, &saved, lane);
                    }
                }
            }
        }
    }

    /// Steps `lanes` (at most `M`) in a gathered `M`-lane world.
    fn step_gathered<const M: usize>(&mut self, dt: f64, lanes: &[usize]) {
        debug_assert!(!lanes.is_empty() && lanes.len() <= M);
        let mut sub = DroneLanes::<M>::splat(1.0, 1.0);
        for k in 0..M {
            // Padding lanes repeat the last real one: finite, harmless data.
            sub.copy_lane_from(k, self, lanes[k.min(lanes.len() - 1)]);
        }
        sub.step(dt);
        for (k, &lane) in lanes.iter().enumerate() {
            self.copy_lane_from(lane, &sub, k);
        }
    }

    #[inline(always)]
    fn step_kernel(&mut self, dt: f64) {
        // 1. Positions, with the velocity from before this step's forces.
        for b in 0..3 {
            for k in 0..L {
                self.px[b][k] += (self.vx[b][k] + 0.0) * dt;
                self.py[b][k] += (self.vy[b][k] + 0.0) * dt;
                self.a[b][k] += (self.w[b][k] + 0.0) * dt;
            }
        }
        for b in 0..3 {
            for k in 0..L {
                let a = self.a[b][k];
                self.c[b][k] = a.cos();
                self.s[b][k] = a.sin();
            }
        }

        // 2. Joint pre-step.
        let bias_factor = if dt == DT {
            BIAS_FACTOR_DT
        } else {
            -(1.0 - 0.0f64.powf(dt)) / dt
        };
        let joints = [
            self.pre_step(0, bias_factor),
            self.pre_step(1, bias_factor),
            self.pre_step(2, bias_factor),
            self.pre_step(3, bias_factor),
            self.pre_step(4, bias_factor),
            self.pre_step(5, bias_factor),
        ];

        // 3. Velocities; forces are consumed. The motors' force is 0.
        let mut frame = self.velocity(FRAME);
        let mut left = self.velocity(LEFT);
        let mut right = self.velocity(RIGHT);
        for k in 0..L {
            let (m_inv, i_inv) = (self.m_inv[FRAME][k], self.i_inv[FRAME][k]);
            frame.x[k] = frame.x[k] * 1.0 + (0.0 + self.fx[k] * m_inv) * dt;
            frame.y[k] = frame.y[k] * 1.0 + (GRAVITY + self.fy[k] * m_inv) * dt;
            frame.w[k] = frame.w[k] * 1.0 + self.t[k] * i_inv * dt;
        }
        for (b, v) in [(LEFT, &mut left), (RIGHT, &mut right)] {
            for k in 0..L {
                let (m_inv, i_inv) = (self.m_inv[b][k], self.i_inv[b][k]);
                v.x[k] = v.x[k] * 1.0 + (0.0 + 0.0 * m_inv) * dt;
                v.y[k] = v.y[k] * 1.0 + (GRAVITY + 0.0 * m_inv) * dt;
                v.w[k] = v.w[k] * 1.0 + 0.0 * i_inv * dt;
            }
        }
        self.fx = [0.0; L];
        self.fy = [0.0; L];
        self.t = [0.0; L];

        let m_inv = self.m_inv;
        let i_inv = self.i_inv;
        let mut jx = self.jx;
        let mut jy = self.jy;

        // 4. Warm start from the previous step's accumulated impulses.
        let mut coef = [0.0; L];
        for k in 0..L {
            coef[k] = if self.prev_dt[k] == 0.0 {
                0.0
            } else {
                dt / self.prev_dt[k]
            };
        }
        // Joints written out one by one so every body index is a constant
        // and the velocities stay in registers.
        macro_rules! each_joint {
            ($op:ident) => {
                $op!(0, left, LEFT);
                $op!(1, left, LEFT);
                $op!(2, left, LEFT);
                $op!(3, right, RIGHT);
                $op!(4, right, RIGHT);
                $op!(5, right, RIGHT);
            };
        }
        macro_rules! warm {
            ($ji:literal, $motor:ident, $ia:expr) => {{
                let mut j = [[0.0; L]; 2];
                for k in 0..L {
                    j[0][k] = jx[$ji][k] * coef[k];
                    j[1][k] = jy[$ji][k] * coef[k];
                }
                apply_pair(
                    &mut $motor,
                    &mut frame,
                    (&m_inv[$ia], &i_inv[$ia]),
                    (&m_inv[FRAME], &i_inv[FRAME]),
                    &joints[$ji],
                    &j,
                );
            }};
        }
        each_joint!(warm);

        // 5. Sequential impulses.
        macro_rules! solve {
            ($ji:literal, $motor:ident, $ia:expr) => {
                solve_joint(
                    &mut $motor,
                    &mut frame,
                    (&m_inv[$ia], &i_inv[$ia]),
                    (&m_inv[FRAME], &i_inv[FRAME]),
                    &joints[$ji],
                    (&mut jx[$ji], &mut jy[$ji]),
                )
            };
        }
        for _ in 0..ITERATIONS {
            each_joint!(solve);
        }

        for (b, v) in [(FRAME, frame), (LEFT, left), (RIGHT, right)] {
            self.vx[b] = v.x;
            self.vy[b] = v.y;
            self.w[b] = v.w;
        }
        self.jx = jx;
        self.jy = jy;

        // 6.
        self.prev_dt = [dt; L];
    }

    #[inline(always)]
    fn velocity(&self, b: usize) -> Vel<L> {
        Vel {
            x: self.vx[b],
            y: self.vy[b],
            w: self.w[b],
        }
    }

    /// Joint `ji`'s arms, inverse effective mass and bias, from the angles
    /// and positions after step 1.
    #[inline(always)]
    fn pre_step(&self, ji: usize, bias_factor: f64) -> JointLanes<L> {
        let (ia, anchor_a, anchor_b) = JOINTS[ji];
        let mut j = JointLanes {
            r1x: [0.0; L],
            r1y: [0.0; L],
            r2x: [0.0; L],
            r2y: [0.0; L],
            ka: [0.0; L],
            kb: [0.0; L],
            kd: [0.0; L],
            bx: [0.0; L],
            by: [0.0; L],
        };
        for k in 0..L {
            let (r1x, r1y) = self.rot(ia, k, anchor_a[0], anchor_a[1]);
            let (r2x, r2y) = self.rot(FRAME, k, anchor_b[0], anchor_b[1]);
            let (a_m, a_i) = (self.m_inv[ia][k], self.i_inv[ia][k]);
            let (b_m, b_i) = (self.m_inv[FRAME][k], self.i_inv[FRAME][k]);
            let m_sum = a_m + b_m;
            let (mut k11, mut k12, mut k22) = (m_sum, 0.0, m_sum);
            for (rx, ry, i_inv) in [(r1x, r1y, a_i), (r2x, r2y, b_i)] {
                let xsq = rx * rx * i_inv;
                let ysq = ry * ry * i_inv;
                let nxy = -rx * ry * i_inv;
                k11 += ysq;
                k12 += nxy;
                k22 += xsq;
            }
            // k21 would repeat k12's operations exactly.
            let k21 = k12;
            let det_inv = 1.0 / (k11 * k22 - k12 * k21);
            j.ka[k] = k22 * det_inv;
            j.kb[k] = -k12 * det_inv;
            j.kd[k] = k11 * det_inv;
            j.r1x[k] = r1x;
            j.r1y[k] = r1y;
            j.r2x[k] = r2x;
            j.r2y[k] = r2y;
            let dx = (self.px[FRAME][k] + r2x) - (self.px[ia][k] + r1x);
            let dy = (self.py[FRAME][k] + r2y) - (self.py[ia][k] + r1y);
            j.bx[k] = dx * bias_factor;
            j.by[k] = dy * bias_factor;
        }
        j
    }
}

/// Inverse mass and inverse moment of one body over all lanes.
type Inv<'a, const L: usize> = (&'a [f64; L], &'a [f64; L]);

/// Applies impulse −j to the motor at arm r1 and +j to the frame at arm r2
/// (`cpApplyImpulses`), lane by lane.
#[inline(always)]
fn apply_pair<const L: usize>(
    motor: &mut Vel<L>,
    frame: &mut Vel<L>,
    (m_m, m_i): Inv<L>,
    (f_m, f_i): Inv<L>,
    joint: &JointLanes<L>,
    j: &[[f64; L]; 2],
) {
    for k in 0..L {
        let (jx, jy) = (-j[0][k], -j[1][k]);
        motor.x[k] += jx * m_m[k];
        motor.y[k] += jy * m_m[k];
        motor.w[k] += m_i[k] * (joint.r1x[k] * jy - joint.r1y[k] * jx);
        let (jx, jy) = (j[0][k], j[1][k]);
        frame.x[k] += jx * f_m[k];
        frame.y[k] += jy * f_m[k];
        frame.w[k] += f_i[k] * (joint.r2x[k] * jy - joint.r2y[k] * jx);
    }
}

/// One sequential-impulse update of one joint in every lane: the impulse
/// that cancels the relative anchor velocity (minus the bias), accumulated,
/// and its increment applied.
#[inline(always)]
fn solve_joint<const L: usize>(
    motor: &mut Vel<L>,
    frame: &mut Vel<L>,
    motor_inv: Inv<L>,
    frame_inv: Inv<L>,
    joint: &JointLanes<L>,
    (acc_x, acc_y): (&mut [f64; L], &mut [f64; L]),
) {
    let mut d = [[0.0; L]; 2];
    for k in 0..L {
        let v1x = motor.x[k] + -joint.r1y[k] * motor.w[k];
        let v1y = motor.y[k] + joint.r1x[k] * motor.w[k];
        let v2x = frame.x[k] + -joint.r2y[k] * frame.w[k];
        let v2y = frame.y[k] + joint.r2x[k] * frame.w[k];
        let vrx = v2x - v1x;
        let vry = v2y - v1y;
        let ex = joint.bx[k] - vrx;
        let ey = joint.by[k] - vry;
        let j0 = ex * joint.ka[k] + ey * joint.kb[k];
        let j1 = ex * joint.kb[k] + ey * joint.kd[k];
        let (old0, old1) = (acc_x[k], acc_y[k]);
        let acc0 = old0 + j0;
        let acc1 = old1 + j1;
        acc_x[k] = acc0;
        acc_y[k] = acc1;
        // Not always bit-equal to j: the spec applies the increment.
        d[0][k] = acc0 - old0;
        d[1][k] = acc1 - old1;
    }
    apply_pair(motor, frame, motor_inv, frame_inv, joint, &d);
}

/// Force application on one lane's frame body.
pub struct FrameMut<'a, const L: usize> {
    drone: &'a mut DroneLanes<L>,
    lane: usize,
}

impl<const L: usize> FrameMut<'_, L> {
    /// The frame's position \[px\].
    pub fn p(&self) -> [f64; 2] {
        [
            self.drone.px[FRAME][self.lane],
            self.drone.py[FRAME][self.lane],
        ]
    }

    /// Adds a world-frame force at a world point \[px\]
    /// (`cpBodyApplyForceAtWorldPoint`).
    pub fn apply_force_at_world_point(&mut self, f: [f64; 2], point: [f64; 2]) {
        let (d, k) = (&mut *self.drone, self.lane);
        d.fx[k] += f[0];
        d.fy[k] += f[1];
        // The arm is taken from the transformed origin, not from p directly:
        // the spec keeps that rounding.
        let (rx, ry) = d.rot(FRAME, k, 0.0, 0.0);
        let (ox, oy) = (rx + d.px[FRAME][k], ry + d.py[FRAME][k]);
        let r = [point[0] - ox, point[1] - oy];
        d.t[k] += r[0] * f[1] - r[1] * f[0];
    }

    /// Adds a body-frame force at a body-frame point \[px\]
    /// (`cpBodyApplyForceAtLocalPoint`).
    pub fn apply_force_at_local_point(&mut self, f: [f64; 2], point: [f64; 2]) {
        let (d, k) = (&*self.drone, self.lane);
        let (fx, fy) = d.rot(FRAME, k, f[0], f[1]);
        let (rx, ry) = d.rot(FRAME, k, point[0], point[1]);
        let (px, py) = (rx + d.px[FRAME][k], ry + d.py[FRAME][k]);
        self.apply_force_at_world_point([fx, fy], [px, py]);
    }
}

impl Drone {
    /// A fresh world: bodies at rest at the origin, no warm-start history.
    /// `mass_scale` and `inertia_scale` multiply every body's mass and moment
    /// (1.0 is the reference drone, and bit-exact).
    pub fn new(mass_scale: f64, inertia_scale: f64) -> Self {
        Self::splat(mass_scale, inertia_scale)
    }

    /// Places the assembly as the env's reset does: frame at (x, y) \[px\]
    /// with angle θ \[rad\], the motors at ±[`ARM`] along the body x axis.
    pub fn place(&mut self, x: f64, y: f64, theta: f64) {
        self.place_lane(0, x, y, theta)
    }

    /// The frame body, whose state the observations use.
    pub fn frame(&self) -> Body {
        self.lane_frame(0)
    }

    /// Body `index` ([`FRAME`], [`LEFT`], [`RIGHT`]).
    pub fn body(&self, index: usize) -> Body {
        self.lane_body(0, index)
    }

    /// All three bodies (frame, left, right).
    pub fn bodies(&self) -> [Body; 3] {
        [self.body(FRAME), self.body(LEFT), self.body(RIGHT)]
    }

    /// Force application on the frame body.
    pub fn frame_mut(&mut self) -> FrameMut<'_, 1> {
        self.lane_frame_mut(0)
    }

    /// The 3 × 6 state rows (frame, left, right).
    pub fn rows(&self) -> [[f64; 6]; 3] {
        self.lane_rows(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bias_factor_at_dt_is_minus_sixty() {
        let f = -(1.0 - 0.0f64.powf(DT)) / DT;
        assert_eq!(f.to_bits(), BIAS_FACTOR_DT.to_bits());
        assert_eq!(BIAS_FACTOR_DT, -60.0);
    }

    /// Drives `lane` of a world with deterministic force programme `id`
    /// (thrust-like local forces plus a world-point force).
    fn push<const L: usize>(d: &mut DroneLanes<L>, lane: usize, step: usize, id: usize) {
        let u = ((step * 7 + id * 13) % 17) as f64 / 17.0;
        let mut f = d.lane_frame_mut(lane);
        f.apply_force_at_local_point([0.0, 1000.0 * u], [-ARM, 0.0]);
        f.apply_force_at_local_point([0.0, 900.0 * (1.0 - u)], [ARM, 0.0]);
        if step.is_multiple_of(5) {
            let p = f.p();
            f.apply_force_at_world_point([30.0 * u - 10.0, 5.0], [p[0] + 3.0, p[1] - 1.0]);
        }
    }

    /// A fresh world number `id` in `lane`.
    fn start<const L: usize>(d: &mut DroneLanes<L>, lane: usize, id: usize) {
        let s = id as f64;
        d.reset_lane(lane, 1.0 + 0.1 * (s % 3.0), 1.0 - 0.05 * (s % 4.0));
        d.place_lane(lane, 200.0 + 17.0 * s, 300.0 + 5.0 * s, 0.3 - 0.07 * s);
    }

    fn assert_lane_eq<const L: usize, const M: usize>(
        a: &DroneLanes<L>,
        la: usize,
        b: &DroneLanes<M>,
        lb: usize,
    ) {
        for i in 0..3 {
            let (x, y) = (a.lane_body(la, i), b.lane_body(lb, i));
            for (u, v) in x.row().iter().zip(y.row()) {
                assert_eq!(u.to_bits(), v.to_bits(), "body {i}: {x:?} vs {y:?}");
            }
        }
        let mut single = Drone::new(1.0, 1.0);
        single.copy_lane_from(0, a, la);
        let mut other = Drone::new(1.0, 1.0);
        other.copy_lane_from(0, b, lb);
        assert_eq!(format!("{single:?}"), format!("{other:?}"));
    }

    /// Lanes stepped together, with per-lane masses and forces and masked
    /// steps through both masked paths, equal lone worlds bit for bit.
    fn lanes_equal_single<const L: usize>() {
        let mut lanes = DroneLanes::<L>::splat(1.0, 1.0);
        let mut singles: Vec<Drone> = (0..L).map(|_| Drone::new(1.0, 1.0)).collect();
        for k in 0..L {
            start(&mut lanes, k, k);
            start(&mut singles[k], 0, k);
        }
        for step in 0..300 {
            let mut mask = [true; L];
            if step % 50 == 7 {
                // A fresh episode in some lanes: masked steps follow.
                for k in (step % 3..L).step_by(3) {
                    start(&mut lanes, k, k + step);
                    start(&mut singles[k], 0, k + step);
                }
            }
            if step % 3 == 1 {
                // Every masked path: 0..=L lanes, at rotating positions.
                let count = (step / 3) % (L + 1);
                mask = [false; L];
                for i in 0..count {
                    mask[(step + 5 * i) % L] = true;
                }
                // 5·i repeats lanes when 5 divides L: top up.
                let mut i = 0;
                while mask.iter().filter(|&&m| m).count() < count {
                    mask[i] = true;
                    i += 1;
                }
            }
            for k in 0..L {
                if mask[k] {
                    push(&mut lanes, k, step, k);
                    push(&mut singles[k], 0, step, k);
                }
            }
            lanes.step_masked(DT, &mask);
            for k in 0..L {
                if mask[k] {
                    singles[k].step(DT);
                }
            }
            for k in 0..L {
                assert_lane_eq(&lanes, k, &singles[k], 0);
            }
        }
    }

    #[test]
    fn lanes_are_bit_identical_to_single_worlds() {
        lanes_equal_single::<1>();
        lanes_equal_single::<2>();
        lanes_equal_single::<4>();
        lanes_equal_single::<8>();
        lanes_equal_single::<13>();
        lanes_equal_single::<16>();
    }

    /// Every compiled build of the step (portable, AVX2, AVX-512, whichever
    /// this CPU runs) gives the same bits.
    fn builds_agree<const L: usize>() {
        let mut portable = DroneLanes::<L>::splat(1.0, 1.0);
        for k in 0..L {
            start(&mut portable, k, k + 1);
        }
        let mut builds: Vec<(&str, DroneLanes<L>)> = vec![("dispatched", portable.clone())];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                builds.push(("avx2", portable.clone()));
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                builds.push(("avx512", portable.clone()));
            }
        }
        for step in 0..200 {
            for k in 0..L {
                push(&mut portable, k, step, k);
            }
            portable.step_portable(DT);
            for (name, d) in &mut builds {
                for k in 0..L {
                    push(d, k, step, k);
                }
                match *name {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: only pushed when the CPU has AVX2.
                    "avx2" => unsafe { d.step_avx2(DT) },
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: only pushed when the CPU has AVX-512F.
                    "avx512" => unsafe { d.step_avx512(DT) },
                    _ => d.step(DT),
                }
                assert_eq!(format!("{d:?}"), format!("{portable:?}"), "{name}, L = {L}");
            }
        }
    }

    #[test]
    fn all_builds_of_the_step_agree() {
        builds_agree::<1>();
        builds_agree::<4>();
        builds_agree::<8>();
        builds_agree::<16>();
    }

    #[test]
    fn masked_step_leaves_other_lanes_and_their_forces_alone() {
        let mut d = DroneLanes::<8>::splat(1.0, 1.0);
        for k in 0..8 {
            start(&mut d, k, k);
            push(&mut d, k, 0, k);
        }
        let before = d.clone();
        let mask = [false, true, false, false, false, false, true, false];
        d.step_masked(DT, &mask);
        for k in 0..8 {
            let (x, y) = (d.lane_frame(k), before.lane_frame(k));
            if mask[k] {
                assert_ne!(x, y);
                assert_eq!(x.f, [0.0, 0.0]);
            } else {
                assert_eq!(x, y);
                assert_ne!(x.f, [0.0, 0.0]);
            }
        }
    }

    #[test]
    fn reset_lane_clears_warm_start_and_forces() {
        let mut d = DroneLanes::<2>::splat(1.0, 1.0);
        for k in 0..2 {
            start(&mut d, k, k);
        }
        for step in 0..20 {
            push(&mut d, 0, step, 0);
            push(&mut d, 1, step, 1);
            d.step(DT);
        }
        push(&mut d, 1, 0, 1);
        start(&mut d, 1, 5);
        let mut fresh = Drone::new(1.0, 1.0);
        start(&mut fresh, 0, 5);
        assert_lane_eq(&d, 1, &fresh, 0);
    }
}
