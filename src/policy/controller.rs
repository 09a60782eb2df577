//! The learned policy as a [`Controller`]: the observation from the one builder
//! ([`tasks::observe`]), packed into the policy row ([`pack_input`]) and run by tract through
//! [`OnnxPolicy`] (plan built once at load, buffers reused). The daemon's pilot builds the
//! observation once per tick for its log and hands it in ([`Controller::act_observed`]);
//! [`Controller::act`] (evaluation) builds it here. A failed or non-finite inference comes out
//! as a NaN action, which the safety gate turns into a failsafe in the same tick.

use crate::control::{ControlInput, Controller};
use crate::policy::network::{pack_input, INPUT_WIDTH};
use crate::policy::OnnxPolicy;
use crate::tasks::{self, TaskKind};

pub struct PolicyController {
    policy: OnnxPolicy,
    row: [f32; INPUT_WIDTH],
    /// Inferences that failed (non-finite input or output, tract error).
    pub failures: u64,
}

impl PolicyController {
    pub fn new(policy: OnnxPolicy) -> Self {
        Self {
            policy,
            row: [0.0; INPUT_WIDTH],
            failures: 0,
        }
    }

    pub fn policy(&self) -> &OnnxPolicy {
        &self.policy
    }
}

/// One inference of `policy` on `obs` for task `kind`, packed into `row`; NaN when it fails.
fn infer(
    policy: &mut OnnxPolicy,
    row: &mut [f32; INPUT_WIDTH],
    failures: &mut u64,
    kind: TaskKind,
    obs: &[f32],
) -> [f32; 4] {
    pack_input(kind.index(), obs, row);
    match policy.act(row) {
        Ok(a) => a,
        Err(_) => {
            *failures += 1;
            [f32::NAN; 4]
        }
    }
}

impl Controller for PolicyController {
    fn name(&self) -> String {
        format!("policy {}", self.policy.path().display())
    }

    fn act(&mut self, input: &ControlInput<'_>) -> [f32; 4] {
        let mut obs = [0.0; tasks::MAX_OBS_LEN];
        tasks::observe(input.task, input.state, &input.a_prev, &mut obs);
        let n = tasks::obs_len(input.task.kind());
        self.act_observed(input, obs.get(..n).unwrap_or(&[]))
    }

    fn act_observed(&mut self, input: &ControlInput<'_>, obs: &[f32]) -> [f32; 4] {
        let kind = input.task.kind();
        infer(
            &mut self.policy,
            &mut self.row,
            &mut self.failures,
            kind,
            obs,
        )
    }
}
