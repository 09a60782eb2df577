//! The learned policy as a [`Controller`]: the observation from the one builder
//! ([`tasks::observe`]), packed into the policy row ([`pack_input`]) and run by tract through
//! [`OnnxPolicy`] (plan built once at load, buffers reused). A failed or non-finite inference
//! comes out as a NaN action, which the safety gate turns into a failsafe in the same tick.

use crate::control::{ControlInput, Controller};
use crate::policy::network::{pack_input, INPUT_WIDTH};
use crate::policy::OnnxPolicy;
use crate::tasks;

pub struct PolicyController {
    policy: OnnxPolicy,
    obs: [f32; tasks::MAX_OBS_LEN],
    row: [f32; INPUT_WIDTH],
    /// Inferences that failed (non-finite input or output, tract error).
    pub failures: u64,
}

impl PolicyController {
    pub fn new(policy: OnnxPolicy) -> Self {
        Self {
            policy,
            obs: [0.0; tasks::MAX_OBS_LEN],
            row: [0.0; INPUT_WIDTH],
            failures: 0,
        }
    }

    pub fn policy(&self) -> &OnnxPolicy {
        &self.policy
    }
}

impl Controller for PolicyController {
    fn name(&self) -> String {
        format!("policy {}", self.policy.path().display())
    }

    fn act(&mut self, input: &ControlInput<'_>) -> [f32; 4] {
        let kind = input.task.kind();
        tasks::observe(input.task, input.state, &input.a_prev, &mut self.obs);
        pack_input(
            kind.index(),
            &self.obs[..tasks::obs_len(kind)],
            &mut self.row,
        );
        match self.policy.act(&self.row) {
            Ok(a) => a,
            Err(_) => {
                self.failures += 1;
                [f32::NAN; 4]
            }
        }
    }
}
