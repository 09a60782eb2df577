//! The reward terms of the three tasks (docs/DESIGN.md §7, the paper's Table "reward parameters"),
//! one function per task returning every term separately so each can be tested and logged. The
//! coefficients come from `tasks.toml`; norms are Euclidean; actions are in policy space.

use super::config::{RacingConfig, StabilizeConfig, TrackTaskConfig};
use crate::physics::QuadState;
use nalgebra::Vector3;

/// ‖a − b‖ of two actions.
pub fn action_change(a: &[f32; 4], b: &[f32; 4]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = *x as f64 - *y as f64;
            d * d
        })
        .sum::<f64>()
        .sqrt()
}

/// Angle between the camera axis (body x) and the direction from the vehicle to `target`,
/// rad in [0, π]; zero when the vehicle sits on the target.
pub fn camera_angle(state: &QuadState, target: &Vector3<f64>) -> f64 {
    let cam = state.q * Vector3::x();
    let d = target - state.p;
    let n = d.norm();
    if n < 1e-9 {
        return 0.0;
    }
    (cam.dot(&d) / n).clamp(-1.0, 1.0).acos()
}

/// Racing terms of one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RacingTerms {
    /// alpha1 (d(t−1) − d(t)).
    pub progress: f64,
    /// alpha2 exp(alpha3 δcam⁴).
    pub perception: f64,
    /// alpha4 ‖u_t − u_{t−1}‖.
    pub action_change: f64,
    /// alpha5 ‖ω‖.
    pub body_rate: f64,
    /// alpha6 (+5) on a pass.
    pub pass: f64,
    /// alpha7 (−10) on a crash.
    pub crash: f64,
}

impl RacingTerms {
    pub fn total(&self) -> f64 {
        self.progress
            + self.perception
            + self.action_change
            + self.body_rate
            + self.pass
            + self.crash
    }
}

/// Racing: `d_prev`, `d_now` are the distances to the centre of the gate that was next when the
/// step began; `target` is the centre of the gate that is next now (the camera's goal).
#[allow(clippy::too_many_arguments)]
pub fn racing_terms(
    c: &RacingConfig,
    d_prev: f64,
    d_now: f64,
    state: &QuadState,
    target: &Vector3<f64>,
    action: &[f32; 4],
    a_prev: &[f32; 4],
    pass_error: Option<f64>,
    crashed: bool,
) -> RacingTerms {
    let delta = camera_angle(state, target);
    RacingTerms {
        progress: c.progress * (d_prev - d_now),
        perception: c.perception * (c.perception_exp * delta.powi(4)).exp(),
        action_change: c.action_change * action_change(action, a_prev),
        body_rate: c.body_rate * state.omega.norm(),
        pass: match pass_error {
            Some(e) => {
                let half = 0.5 * c.gate_opening_m;
                c.gate_pass + c.gate_centre * (1.0 - e / half).clamp(0.0, 1.0)
            }
            None => 0.0,
        },
        crash: if crashed { c.crash } else { 0.0 },
    }
}

/// Stabilize terms of one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StabilizeTerms {
    /// beta1 |z − z_d|.
    pub height: f64,
    /// beta2 · tilt (angle between body z and world z, rad).
    pub attitude: f64,
    /// beta3 ‖v‖.
    pub velocity: f64,
    /// beta4 ‖ω‖.
    pub body_rate: f64,
    /// beta5 ‖u_t − u_{t−1}‖.
    pub action_change: f64,
    /// beta6 while hovering ([`is_hovering`]).
    pub success: f64,
    /// The crash penalty on a termination.
    pub crash: f64,
    /// Not in the paper: descending close to the ground ([`ground_approach`]).
    pub ground_approach: f64,
    /// Not in the paper: paid while ‖v‖ < `hover_speed_mps`, at any height ([`is_stopped`]).
    pub stopped: f64,
    /// Not in the paper: |ω_z|, the yaw rate (heading is free in a hover).
    pub yaw_rate: f64,
}

impl StabilizeTerms {
    pub fn total(&self) -> f64 {
        self.height
            + self.attitude
            + self.velocity
            + self.body_rate
            + self.action_change
            + self.success
            + self.crash
            + self.ground_approach
            + self.stopped
            + self.yaw_rate
    }
}

/// Stopped: ‖v‖ below `hover_speed_mps` (what t_full measures), whatever the height.
pub fn is_stopped(c: &StabilizeConfig, state: &QuadState) -> bool {
    state.v.norm() < c.hover_speed_mps
}

/// `max(0, -v_z) * max(0, 1 - h / height)`: the descent speed, weighted from 1 at the ground
/// plane to 0 at `height` above it (h = `z - ground_z`).
pub fn ground_approach(state: &QuadState, ground_z: f64, height: f64) -> f64 {
    let h = state.p.z - ground_z;
    (-state.v.z).max(0.0) * (1.0 - h / height).max(0.0)
}

/// Hovering: ‖v‖ below `hover_speed_mps` and within `hover_height_tol_m` of z_d.
pub fn is_hovering(c: &StabilizeConfig, state: &QuadState, z_d: f64) -> bool {
    is_stopped(c, state) && (state.p.z - z_d).abs() < c.hover_height_tol_m
}

pub fn stabilize_terms(
    c: &StabilizeConfig,
    ground_z: f64,
    state: &QuadState,
    z_d: f64,
    action: &[f32; 4],
    a_prev: &[f32; 4],
    crashed: bool,
) -> StabilizeTerms {
    StabilizeTerms {
        height: c.height * (state.p.z - z_d).abs(),
        attitude: c.attitude * state.tilt(),
        velocity: c.velocity * state.v.norm(),
        body_rate: c.body_rate * state.omega.norm(),
        action_change: c.action_change * action_change(action, a_prev),
        success: if !crashed && is_hovering(c, state, z_d) {
            c.success
        } else {
            0.0
        },
        crash: if crashed { c.crash } else { 0.0 },
        ground_approach: c.ground_approach
            * ground_approach(state, ground_z, c.ground_approach_height_m),
        stopped: if !crashed && is_stopped(c, state) {
            c.stopped
        } else {
            0.0
        },
        yaw_rate: c.yaw_rate * state.omega.z.abs(),
    }
}

/// Track terms of one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrackTerms {
    /// lambda1 ‖v − v_d‖.
    pub velocity: f64,
    /// lambda2 ‖ω‖.
    pub body_rate: f64,
    /// lambda3 ‖u_t − u_{t−1}‖.
    pub action_change: f64,
    /// The crash penalty on a termination.
    pub crash: f64,
}

impl TrackTerms {
    pub fn total(&self) -> f64 {
        self.velocity + self.body_rate + self.action_change + self.crash
    }
}

pub fn track_terms(
    c: &TrackTaskConfig,
    state: &QuadState,
    v_d: &Vector3<f64>,
    action: &[f32; 4],
    a_prev: &[f32; 4],
    crashed: bool,
) -> TrackTerms {
    TrackTerms {
        velocity: c.velocity * (state.v - v_d).norm(),
        body_rate: c.body_rate * state.omega.norm(),
        action_change: c.action_change * action_change(action, a_prev),
        crash: if crashed { c.crash } else { 0.0 },
    }
}
