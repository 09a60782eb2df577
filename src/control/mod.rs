//! Controllers: one small trait over the shared state type, implemented by the learned policy
//! and by the classical controller (the daemon's hover/land failsafe and the evaluation
//! baseline). Evaluation, SITL and `fly` drive every controller through [`Controller`] and turn
//! its action into a flight-controller command with the one [`crate::physics::ActionMap`].

pub mod classical;

pub use classical::{ClassicalConfig, ClassicalController, ClassicalMode};

use crate::physics::QuadState;
use crate::tasks::TaskContext;

/// What a controller is told each control step.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput<'a> {
    /// The vehicle state as the controller may know it (sensor-corrupted in simulation).
    pub state: &'a QuadState,
    /// The task being flown and its context (next gate, z_d, v_d).
    pub task: &'a TaskContext,
    /// The action sent at the previous step (part of the observation).
    pub a_prev: [f32; 4],
}

/// A controller: state and task in, action in policy space [-1, 1]^4 out (collective thrust,
/// body rates; mapped to a command by `ActionMap`). Implementations used in flight must not
/// panic, block or allocate in [`Controller::act`].
pub trait Controller: Send {
    fn name(&self) -> String;
    /// Forget everything learned from earlier steps (a new episode or flight).
    fn reset(&mut self) {}
    fn act(&mut self, input: &ControlInput<'_>) -> [f32; 4];
    /// [`Controller::act`] on `obs`, the observation of `input` the one builder
    /// (`tasks::observe`) already made, `tasks::obs_len` long: a controller that flies on the
    /// observation takes it instead of building it again; the others ignore it.
    fn act_observed(&mut self, input: &ControlInput<'_>, obs: &[f32]) -> [f32; 4] {
        let _ = obs;
        self.act(input)
    }
}

impl<C: Controller + ?Sized> Controller for Box<C> {
    fn name(&self) -> String {
        (**self).name()
    }
    fn reset(&mut self) {
        (**self).reset()
    }
    fn act(&mut self, input: &ControlInput<'_>) -> [f32; 4] {
        (**self).act(input)
    }
    fn act_observed(&mut self, input: &ControlInput<'_>, obs: &[f32]) -> [f32; 4] {
        (**self).act_observed(input, obs)
    }
}
