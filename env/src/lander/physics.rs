//! The Box2D world of LunarLander-v3 rebuilt on rapier2d, with the Box2D behaviours that a port
//! must reproduce explicitly (reference §1.19): origin vs centre of mass, leg reference angles,
//! the 0.01 m skin, sqrt friction mixing, Collide-first contact flags, one-step forces, an
//! unwrapped angle, and island sleep as the landing test.

use std::collections::VecDeque;

use rapier2d::prelude::*;

use super::constants::*;

/// Ground colliders are in group 1; hull and legs in group 2 and collide only with group 1.
fn ground_groups() -> InteractionGroups {
    InteractionGroups::new(Group::GROUP_1, Group::ALL, InteractionTestMode::And)
}
fn lander_groups() -> InteractionGroups {
    InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And)
}

/// A fixture as Box2D builds it here: its Box2D friction, no restitution, the 0.01 m skin.
///
/// Rapier has no geometric-mean friction rule; with `Multiply`, giving every collider the square
/// root of its Box2D friction makes each pair's friction `sqrt(f1 f2)` exactly as in Box2D.
fn fixture(shape: ColliderBuilder, box2d_friction: f64, groups: InteractionGroups) -> ColliderBuilder {
    shape
        .friction(box2d_friction.sqrt() as f32)
        .friction_combine_rule(CoefficientCombineRule::Multiply)
        .restitution(0.0)
        .contact_skin(SKIN_M as f32)
        .collision_groups(groups)
}

fn v(x: f64, y: f64) -> Vector {
    Vector::new(x as f32, y as f32)
}

/// The terrain of one episode: the 11 chunk points and the pad.
#[derive(Debug, Clone, PartialEq)]
pub struct Terrain {
    pub chunk_x_m: [f64; CHUNKS],
    pub smooth_y_m: [f64; CHUNKS],
}

impl Terrain {
    /// Builds it from the 12 heights drawn at reset (§1.4).
    pub fn from_heights(mut height: [f64; CHUNKS + 1]) -> Self {
        for h in &mut height[CHUNKS / 2 - 2..=CHUNKS / 2 + 2] {
            *h = HELIPAD_Y_M;
        }
        let mut chunk_x_m = [0.0; CHUNKS];
        let mut smooth_y_m = [0.0; CHUNKS];
        for i in 0..CHUNKS {
            chunk_x_m[i] = W_M / (CHUNKS - 1) as f64 * i as f64;
            // Python's height[i-1] at i = 0 is height[-1], the 12th value.
            let previous = if i == 0 { height[CHUNKS] } else { height[i - 1] };
            smooth_y_m[i] = 0.33 * (previous + height[i] + height[i + 1]);
        }
        Self { chunk_x_m, smooth_y_m }
    }

    /// Height of the terrain line at `x_m` (0 outside the world, where only the base edge is).
    pub fn height_at(&self, x_m: f64) -> f64 {
        let step = self.chunk_x_m[1] - self.chunk_x_m[0];
        if !(0.0..=W_M).contains(&x_m) {
            return 0.0;
        }
        let i = ((x_m / step) as usize).min(CHUNKS - 2);
        let t = (x_m - self.chunk_x_m[i]) / step;
        self.smooth_y_m[i] + t * (self.smooth_y_m[i + 1] - self.smooth_y_m[i])
    }
}

pub struct Physics {
    world: PhysicsWorld,
    pub hull: RigidBodyHandle,
    pub legs: [RigidBodyHandle; 2],
    motors: [LegMotor; 2],
    terrain: Terrain,
    hull_collider: ColliderHandle,
    leg_colliders: [ColliderHandle; 2],
    /// The base edge, then the terrain polyline.
    ground_colliders: Vec<ColliderHandle>,
    /// Per leg, which ground colliders it touched after the last step (bit i = collider i).
    leg_touching: [u32; 2],
    /// Box2D's `ground_contact` flag: set by any BeginContact, cleared by any EndContact.
    pub leg_contact: [bool; 2],
    /// Set when the hull first touches anything; stays set.
    pub hull_touched: bool,
    /// The hull's angle, accumulated (Box2D never wraps it).
    pub angle_rad: f64,
    sleep_timer_s: [f64; 3],
    /// The bodies' poses before each of the last [`REST_WINDOW_STEPS`] steps, oldest first.
    rest_window: VecDeque<[(Vector, f32); 3]>,
    pending_force: Vector,
    pending_torque: f32,
}

/// A copy that continues exactly as the original would: every set (bodies, colliders, joints,
/// islands, broad and narrow phase with their contact manifolds, CCD) is cloned; the two
/// pipelines hold only per-step workspace (rapier's own words) and start fresh. Checked bit for
/// bit by `a_cloned_world_continues_as_the_original_does`. This is what lets a reference
/// (the study's hindsight oracle) fly both arms of a decision from one state.
impl Clone for Physics {
    fn clone(&self) -> Self {
        let w = &self.world;
        Self {
            world: PhysicsWorld {
                gravity: w.gravity,
                integration_parameters: w.integration_parameters,
                physics_pipeline: rapier2d::prelude::PhysicsPipeline::new(),
                collision_pipeline: rapier2d::prelude::CollisionPipeline::new(),
                islands: w.islands.clone(),
                broad_phase: w.broad_phase.clone(),
                narrow_phase: w.narrow_phase.clone(),
                bodies: w.bodies.clone(),
                colliders: w.colliders.clone(),
                impulse_joints: w.impulse_joints.clone(),
                multibody_joints: w.multibody_joints.clone(),
                soft_bodies: w.soft_bodies.clone(),
                ccd_solver: w.ccd_solver.clone(),
            },
            hull: self.hull,
            legs: self.legs,
            motors: self.motors,
            terrain: self.terrain.clone(),
            hull_collider: self.hull_collider,
            leg_colliders: self.leg_colliders,
            ground_colliders: self.ground_colliders.clone(),
            leg_touching: self.leg_touching,
            leg_contact: self.leg_contact,
            hull_touched: self.hull_touched,
            angle_rad: self.angle_rad,
            sleep_timer_s: self.sleep_timer_s,
            rest_window: self.rest_window.clone(),
            pending_force: self.pending_force,
            pending_torque: self.pending_torque,
        }
    }
}

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics")
            .field("hull_origin", &self.hull_origin())
            .field("angle_rad", &self.angle_rad)
            .field("leg_contact", &self.leg_contact)
            .field("hull_touched", &self.hull_touched)
            .finish_non_exhaustive()
    }
}

impl Physics {
    pub fn new(gravity_m_s2: f64, terrain: &Terrain) -> Self {
        let mut world = PhysicsWorld {
            gravity: v(0.0, gravity_m_s2),
            integration_parameters: solver_parameters(),
            ..Default::default()
        };

        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        let mut ground_colliders = Vec::with_capacity(CHUNKS);
        // The base edge is made through `shapes=`, so it keeps Box2D's default friction 0.2.
        let base = fixture(ColliderBuilder::segment(v(0.0, 0.0), v(W_M, 0.0)), 0.2, ground_groups());
        ground_colliders.push(world.colliders.insert_with_parent(base, ground, &mut world.bodies));
        // The ten terrain edges as one polyline: one collider pair per lander body instead of
        // ten, and no flicker of manifolds between the edges meeting at a vertex.
        let points: Vec<Vector> = (0..CHUNKS).map(|i| v(terrain.chunk_x_m[i], terrain.smooth_y_m[i])).collect();
        let terrain_collider = fixture(ColliderBuilder::polyline(points, None), 0.1, ground_groups());
        ground_colliders.push(world.colliders.insert_with_parent(terrain_collider, ground, &mut world.bodies));

        let start = v(W_M / 2.0, H_M);
        let hull = world.bodies.insert(RigidBodyBuilder::dynamic().translation(start).can_sleep(false));
        let hull_points: Vec<Vector> = LANDER_POLY_PX.iter().map(|&(x, y)| v(x / SCALE, y / SCALE)).collect();
        let hull_shape = ColliderBuilder::convex_hull(&hull_points).unwrap_or_else(|| ColliderBuilder::ball(0.5));
        let hull_collider = world.colliders.insert_with_parent(
            fixture(hull_shape.density(HULL_DENSITY as f32), 0.1, lander_groups()),
            hull,
            &mut world.bodies,
        );

        let mut legs = [hull; 2];
        let mut leg_colliders = [hull_collider; 2];
        let mut joints = [ImpulseJointHandle::invalid(); 2];
        // legs[0] (i = -1) is the right (+x) leg, legs[1] (i = +1) the left one.
        for (k, i) in [-1.0_f64, 1.0].into_iter().enumerate() {
            let leg = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .translation(v(W_M / 2.0 - i * LEG_AWAY_PX / SCALE, H_M))
                    .rotation((i * 0.05) as f32)
                    .can_sleep(false),
            );
            // Leg friction is not set in the original, so Box2D's default 0.2 applies.
            let leg_shape = ColliderBuilder::cuboid((LEG_W_PX / SCALE) as f32, (LEG_H_PX / SCALE) as f32);
            leg_colliders[k] = world.colliders.insert_with_parent(
                fixture(leg_shape.density(LEG_DENSITY as f32), 0.2, lander_groups()),
                leg,
                &mut world.bodies,
            );
            let limits = if i < 0.0 { [0.4, 0.9] } else { [-0.9, -0.4] };
            // No rapier motor: see `LegMotor`, which drives these limits each step.
            let mut joint = RevoluteJointBuilder::new()
                .local_anchor1(v(0.0, 0.0))
                .local_anchor2(v(i * LEG_AWAY_PX / SCALE, LEG_DOWN_PX / SCALE))
                .limits(limits)
                .build();
            joint.data.local_frame1.rotation = Rotation::new((i * 0.05) as f32);
            joints[k] = world.impulse_joints.insert(hull, leg, joint, true);
            legs[k] = leg;
        }

        Self {
            world,
            hull,
            legs,
            motors: [LegMotor::new(0, joints[0]), LegMotor::new(1, joints[1])],
            terrain: terrain.clone(),
            hull_collider,
            leg_colliders,
            ground_colliders,
            leg_touching: [0; 2],
            leg_contact: [false; 2],
            hull_touched: false,
            angle_rad: 0.0,
            sleep_timer_s: [0.0; 3],
            rest_window: VecDeque::with_capacity(REST_WINDOW_STEPS),
            pending_force: Vector::ZERO,
            pending_torque: 0.0,
        }
    }

    pub fn hull_body(&self) -> &RigidBody {
        &self.world.bodies[self.hull]
    }

    pub fn body(&self, handle: RigidBodyHandle) -> &RigidBody {
        &self.world.bodies[handle]
    }

    /// Body origin of the hull, in metres.
    pub fn hull_origin(&self) -> (f64, f64) {
        let t = self.hull_body().translation();
        (f64::from(t.x), f64::from(t.y))
    }

    /// Centre-of-mass velocity of the hull.
    pub fn hull_velocity(&self) -> (f64, f64) {
        let l = self.hull_body().linvel();
        (f64::from(l.x), f64::from(l.y))
    }

    pub fn hull_angular_velocity(&self) -> f64 {
        f64::from(self.hull_body().angvel())
    }

    /// `ApplyForceToCenter` on the hull: a force lasting the next step only.
    pub fn apply_force_to_center(&mut self, fx: f64, fy: f64) {
        self.pending_force += v(fx, fy);
    }

    /// `ApplyTorque` on the hull for the next step.
    pub fn apply_torque(&mut self, torque: f64) {
        self.pending_torque += torque as f32;
    }

    /// `ApplyLinearImpulse` on the hull at a world point.
    pub fn apply_impulse_at(&mut self, impulse: (f64, f64), point: (f64, f64)) {
        let body = &mut self.world.bodies[self.hull];
        body.apply_impulse_at_point(v(impulse.0, impulse.1), v(point.0, point.1), true);
    }

    /// One `world.Step(1/50)`, then the contact flags and sleep timers it implies.
    pub fn step(&mut self) {
        // Box2D integrates v += dt (g + F/m) before solving, which is an impulse F dt applied
        // just before the step; rapier's forces would persist across steps, impulses do not.
        let dt = DT_S as f32;
        if self.pending_force != Vector::ZERO || self.pending_torque != 0.0 {
            let body = &mut self.world.bodies[self.hull];
            body.apply_impulse(self.pending_force * dt, true);
            body.apply_torque_impulse(self.pending_torque * dt, true);
            self.pending_force = Vector::ZERO;
            self.pending_torque = 0.0;
        }
        self.apply_leg_motors();
        let before = self.poses();
        let raw_before = before[0].1;
        self.world.step();
        let raw_after = self.hull_body().rotation().angle();
        self.angle_rad += f64::from(wrap_pi(raw_after - raw_before));
        self.update_contacts();
        self.update_sleep_timers(before);
    }

    /// Whether leg `k` may reach the ground within the next step: its lowest corner is closer to
    /// the terrain below it than twice its descent per step plus 5 cm.
    fn leg_near_ground(&self, k: usize) -> bool {
        let clearance = self
            .leg_corners(k)
            .iter()
            .map(|c| f64::from(c.y) - self.terrain.height_at(f64::from(c.x)))
            .fold(f64::INFINITY, f64::min);
        let descent_m = f64::from((-self.world.bodies[self.legs[k]].linvel().y).max(0.0)) * DT_S;
        clearance < 2.0 * descent_m + 0.05 + 2.0 * SKIN_M
    }

    /// Box2D's leg motors, emulated with the joint limits (see [`LegMotor`]).
    fn apply_leg_motors(&mut self) {
        let hull_w = self.hull_body().angvel();
        let substep_s = DT_S as f32 / self.world.integration_parameters.num_solver_iterations.max(1) as f32;
        let near_ground = [0, 1].map(|k| self.leg_near_ground(k));
        let mut hull_torque = 0.0_f32;
        for (k, near_ground) in near_ground.into_iter().enumerate() {
            let angle = self.joint_angle(k);
            let motor = &mut self.motors[k];
            let fold_rate = (self.world.bodies[self.legs[k]].angvel() - hull_w) * motor.fold_sign;
            let Some(joint) = self.world.impulse_joints.get_mut(motor.joint, false) else { continue };
            // The limit row pushes against folding: its impulse has the sign of the fold direction.
            let stop_torque = motor.fold_sign * joint.data.limits[JointAxis::AngX as usize].impulse / substep_s;
            let (limits, torque) = motor.update(self.leg_touching[k] != 0, near_ground, angle, fold_rate, stop_torque);
            joint.data.set_limits(JointAxis::AngX, limits);
            let leg = &mut self.world.bodies[self.legs[k]];
            leg.reset_torques(false);
            leg.add_torque(torque, true);
            hull_torque -= torque;
        }
        let hull = &mut self.world.bodies[self.hull];
        hull.reset_torques(false);
        hull.add_torque(hull_torque, true);
    }

    /// Rapier's narrow phase runs at the start of its step on the previous positions, as
    /// Box2D's `Collide()` does, so the pairs read here are the ones Box2D's callbacks saw.
    fn update_contacts(&mut self) {
        let np = &self.world.narrow_phase;
        if !self.hull_touched {
            self.hull_touched = np.contact_pairs_with(self.hull_collider).any(|p| p.has_any_active_contact());
        }
        for leg in 0..2 {
            let mut touching = 0_u32;
            for pair in np.contact_pairs_with(self.leg_colliders[leg]).filter(|p| p.has_any_active_contact()) {
                let other = if pair.collider1 == self.leg_colliders[leg] { pair.collider2 } else { pair.collider1 };
                if let Some(index) = self.ground_colliders.iter().position(|&g| g == other) {
                    touching |= 1 << index;
                }
            }
            // Box2D's flag is set by any BeginContact and cleared by any EndContact, so a leg
            // that leaves one of two edges it touches reads 0. With ten edge colliders, rapier's
            // manifolds switched between the two edges at a terrain vertex from step to step
            // where Box2D's hold, and that rule made the flag flicker on a resting leg (the
            // heuristic then fired its engines and never came to rest). The terrain is now one
            // polyline and the flag is "touches the ground", which is what the quirk approximates.
            self.leg_contact[leg] = touching != 0;
            self.leg_touching[leg] = touching;
        }
    }

    /// Box2D resets a body's sleep timer when its speed exceeds the tolerances. Rapier's
    /// end-of-step velocities carry solver vibration at rest (the hull's ω flickers by
    /// ±0.4 rad/s while its angle holds to 1e-3), so speeds here are the motion over the last
    /// [`REST_WINDOW_STEPS`] steps: displacement and rotation divided by the window's time, which
    /// for Box2D's still bodies is the same. One step was not enough: a resting leg's angle
    /// wobbled with a period of 2-4 steps at ±0.04 rad/s, just over the 0.035 rad/s tolerance,
    /// and held 2-5% of heuristic episodes at the time limit though nothing moved on average.
    fn update_sleep_timers(&mut self, before: [(Vector, f32); 3]) {
        if self.rest_window.len() == REST_WINDOW_STEPS {
            self.rest_window.pop_front();
        }
        self.rest_window.push_back(before);
        let window_s = DT_S * self.rest_window.len() as f64;
        let oldest = self.rest_window[0];
        let handles = [self.hull, self.legs[0], self.legs[1]];
        for ((timer, handle), (p0, a0)) in self.sleep_timer_s.iter_mut().zip(handles).zip(oldest) {
            let body = &self.world.bodies[handle];
            let speed = f64::from((body.translation() - p0).length()) / window_s;
            let w = f64::from(wrap_pi(body.rotation().angle() - a0)) / window_s;
            if w.abs() > SLEEP_ANGULAR_TOLERANCE_RAD_S || speed > SLEEP_LINEAR_TOLERANCE_M_S {
                *timer = 0.0;
            } else {
                *timer += DT_S;
            }
        }
    }

    fn poses(&self) -> [(Vector, f32); 3] {
        [self.hull, self.legs[0], self.legs[1]].map(|h| {
            let b = &self.world.bodies[h];
            (b.translation(), b.rotation().angle())
        })
    }

    /// Box2D's island sleep, decided by us: every body of the lander still for half a second.
    pub fn at_rest(&self) -> bool {
        self.sleep_timer_s.iter().all(|&t| t >= TIME_TO_SLEEP_S - 1e-9)
    }

    /// World-space vertices of the hull and leg polygons, for rendering.
    pub fn polygons(&self) -> [Vec<(f64, f64)>; 3] {
        let hull = self.hull_body();
        let hull_poly = LANDER_POLY_PX
            .iter()
            .map(|&(x, y)| {
                let p = hull.position() * v(x / SCALE, y / SCALE);
                (f64::from(p.x), f64::from(p.y))
            })
            .collect();
        let leg_poly = |k: usize| self.leg_corners(k).iter().map(|p| (f64::from(p.x), f64::from(p.y))).collect();
        [hull_poly, leg_poly(0), leg_poly(1)]
    }

    /// World-space corners of leg `k`'s box.
    fn leg_corners(&self, k: usize) -> [Vector; 4] {
        let body = &self.world.bodies[self.legs[k]];
        let (hw, hh) = ((LEG_W_PX / SCALE) as f32, (LEG_H_PX / SCALE) as f32);
        [(-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh)].map(|(x, y)| body.position() * Vector::new(x, y))
    }

    /// How far each leg's joint anchor has drifted from the hull's origin, in metres (a rigid
    /// joint keeps this near zero).
    pub fn joint_anchor_errors_m(&self) -> [f64; 2] {
        let origin = self.hull_body().translation();
        [0, 1].map(|k| {
            let i = if k == 0 { -1.0 } else { 1.0 };
            let anchor = self.world.bodies[self.legs[k]].position() * v(i * LEG_AWAY_PX / SCALE, LEG_DOWN_PX / SCALE);
            f64::from((anchor - origin).length())
        })
    }

    /// Joint angles as Box2D reports them: (leg - hull) - reference angle.
    pub fn joint_angles(&self) -> [f64; 2] {
        [0, 1].map(|k| f64::from(self.joint_angle(k)))
    }

    fn joint_angle(&self, k: usize) -> f32 {
        let relative = self.world.bodies[self.legs[k]].rotation().angle() - self.hull_body().rotation().angle();
        wrap_pi(relative) - self.motors[k].reference
    }
}

/// The rest test's window (see `Physics::update_sleep_timers`).
const REST_WINDOW_STEPS: usize = 4;

/// Torque with which a leg is kept pressed on its stop, so that it follows a returning stop.
const LEG_PRESS_NM: f32 = 5.0;

/// Box2D's leg motor (a velocity constraint: speed 0.3 rad/s towards the splayed limit, at most
/// 40 N·m) rebuilt from parts rapier solves well. Rapier's own motor gives no holding torque
/// under load here (measured: a 20 N·m load folds the leg whatever its max force), and an
/// explicit spring-damper either folds or jitters, which breaks the rest test. So:
/// - holding (in flight, and on the ground under loads the motor bears): a rigid stop on the
///   fold side of the joint (a limit), which takes whatever load the motor would while it stays
///   within 40 N·m; the leg moves with the hull as Box2D's motor keeps it, and at rest on the
///   pad nothing moves;
/// - yielding (just before touchdown, and once the stop carries more than 40 N·m): the stop is
///   released and the saturated motor's 40 N·m acts as a torque, as in Box2D, until the leg
///   stops folding on the ground (or is airborne again);
/// - returning: the stop moves back towards the splayed limit at the motor speed.
#[derive(Debug, Clone, Copy)]
struct LegMotor {
    joint: ImpulseJointHandle,
    /// +1 when folding increases the joint angle (legs[0]), -1 otherwise.
    fold_sign: f32,
    splay_limit: f32,
    fold_limit: f32,
    reference: f32,
    /// Where the fold-side stop is while holding.
    stop: f32,
    yielding: bool,
    /// False until the reset's step has snapped the legs into their limits.
    settled: bool,
}

impl LegMotor {
    fn new(k: usize, joint: ImpulseJointHandle) -> Self {
        if k == 0 {
            Self {
                joint,
                fold_sign: 1.0,
                splay_limit: 0.4,
                fold_limit: 0.9,
                reference: -0.05,
                stop: 0.4,
                yielding: true,
                settled: false,
            }
        } else {
            Self {
                joint,
                fold_sign: -1.0,
                splay_limit: -0.4,
                fold_limit: -0.9,
                reference: 0.05,
                stop: -0.4,
                yielding: true,
                settled: false,
            }
        }
    }

    fn limits(&self, stop: f32) -> [f32; 2] {
        let (a, b) = (self.splay_limit, stop);
        [a.min(b), a.max(b)]
    }

    /// The joint limits and the torque on the leg for the next step. `near_ground`: the leg
    /// may reach the ground within the next step.
    fn update(
        &mut self,
        touching: bool,
        near_ground: bool,
        angle: f32,
        fold_rate: f32,
        stop_torque: f32,
    ) -> ([f32; 2], f32) {
        let towards_splay = -self.fold_sign;
        let clamp = |a: f32| {
            if self.fold_sign > 0.0 {
                a.clamp(self.splay_limit, self.fold_limit)
            } else {
                a.clamp(self.fold_limit, self.splay_limit)
            }
        };
        let max_torque = LEG_SPRING_TORQUE_NM as f32;
        let airborne = !touching && !near_ground;
        if !self.settled {
            // The reset's step: the legs start outside their limits and snap into them with the
            // saturated motor, as in Box2D.
            self.settled = true;
            self.yielding = true;
        } else if self.yielding {
            if airborne || (touching && fold_rate <= 0.0) {
                self.yielding = false;
                self.stop = clamp(angle);
            }
        } else if near_ground && !touching {
            // About to land: meet the impact with the saturated motor, which folds the leg under
            // more than 40 N·m within the step, where a rigid stop would yield a step late.
            self.yielding = true;
        } else if stop_torque + LEG_PRESS_NM > max_torque {
            self.yielding = true;
        } else {
            self.stop = clamp(self.stop + towards_splay * LEG_MOTOR_SPEED_RAD_S as f32 * DT_S as f32);
        }
        if self.yielding {
            (self.limits(self.fold_limit), towards_splay * max_torque)
        } else {
            (self.limits(self.stop), towards_splay * LEG_PRESS_NM)
        }
    }
}

/// Rapier's solver settings, chosen by measurement against the reference distributions
/// (`blendlab lander eval`, seeds 0..199, every policy of the reference table) and speed
/// (`blendlab lander bench`):
/// - 3 substeps, 2 PGS iterations each: with 1 substep the heuristic's legs folded and nearly
///   every landing crashed; 2 doubled the heuristic's crashes (7.5% against Box2D's 3.5%);
///   4 and more matched no better and cost 20-60% more time per step;
/// - friction in the biased pass too (rapier's default solves it in the relax pass only): without
///   it a lander touching down on the pad at 0.3 m/s slid for about 80 steps with its speed
///   decaying exponentially, where Box2D's Coulomb friction (mu = sqrt(0.2 * 0.1)) stops it in
///   about 11; the heuristic's first contact to rest took a median 137 steps (Box2D: 62) and its
///   episodes 366.5 on average (Box2D: 248.9). With it: median about 80 and 264
///   (`examples/rest_time.rs`);
/// - warm-start 0.3 (default 1): fully warm-started, a lander resting on its legs crept sideways
///   at about 0.012 m/s, above Box2D's 0.01 m/s sleep tolerance, and most heuristic episodes ran
///   into the time limit instead of landing; 0.5 did best before friction moved into the biased
///   pass, 0.3 after it (0.4: 6.5% time limits, 0.1: 14.5%);
/// - ground contacts at 30 Hz natural frequency, damping ratio 10 (rapier's default for dynamic
///   pairs; its static default of 60 Hz made resting contacts ring).
fn solver_parameters() -> IntegrationParameters {
    IntegrationParameters {
        dt: DT_S as f32,
        num_solver_iterations: 3,
        num_internal_pgs_iterations: 2,
        num_internal_stabilization_iterations: 1,
        warmstart_coefficient: 0.3,
        friction_in_bias_pass: true,
        static_contact_softness: SpringCoefficients { natural_frequency: 30.0, damping_ratio: 10.0 },
        ..Default::default()
    }
}

fn wrap_pi(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a < -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mass_properties_are_box2d_s() {
        let terrain = Terrain::from_heights([1.0; CHUNKS + 1]);
        let physics = Physics::new(-10.0, &terrain);
        let hull = physics.hull_body();
        assert!((hull.mass() - 4.81667).abs() < 1e-4, "{}", hull.mass());
        let com = hull.mass_properties().local_mprops.local_com;
        assert!(com.x.abs() < 1e-6 && (com.y - 0.101307).abs() < 1e-5, "{com:?}");
        assert!((hull.mass_properties().local_mprops.principal_inertia() - 0.78388).abs() < 1e-4);
        let leg = physics.body(physics.legs[0]);
        assert!((leg.mass() - 0.071111).abs() < 1e-5, "{}", leg.mass());
    }

    #[test]
    fn the_pad_is_flat_at_0_99_of_its_height() {
        let terrain = Terrain::from_heights([0.5; CHUNKS + 1]);
        for i in 4..=6 {
            assert!((terrain.smooth_y_m[i] - 0.99 * HELIPAD_Y_M).abs() < 1e-12);
        }
        assert_eq!(terrain.chunk_x_m[4], HELIPAD_X1_M);
        assert_eq!(terrain.chunk_x_m[6], HELIPAD_X2_M);
    }
}
