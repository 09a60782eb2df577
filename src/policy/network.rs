//! The deployed multi-task actor as plain data: what training produces, what the ONNX exporter
//! writes, and a reference forward pass the exported graph is checked against.
//!
//! Input row (the policy input, [`INPUT_WIDTH`] wide): `[shared obs | task obs, zero padded to
//! MAX_TASK_OBS | task one-hot (N_TASKS)]`, laid out by `tasks::observation_layout` (the one
//! owner of those widths; re-exported here for the network's users). The one-hot both identifies the task
//! (docs/DESIGN.md §5) and routes: every task-specific branch is evaluated and the branch outputs
//! are summed weighted by the one-hot, which selects exactly the active task's branch.
//!
//! Normalisation: the shared part has one normaliser (statistics over all tasks), each task's
//! part its own; `x_norm = clamp((x - mean) * inv_std, -clip, clip)`.

pub use crate::tasks::observation_layout::{
    pack_input, INPUT_WIDTH, MAX_TASK_OBS, N_TASKS, SHARED_OBS,
};
use crate::tasks::TaskKind;

/// Action width: collective thrust + three body rates, each in [-1, 1].
pub const ACTION_DIM: usize = 4;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Tanh,
    Identity,
}

/// A dense layer `y = act(W x + b)`, `W` row-major `[outputs][inputs]` (ONNX Gemm transB = 1).
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub activation: Activation,
}

impl Dense {
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.inputs, "dense layer input width");
        (0..self.outputs)
            .map(|o| {
                let row = &self.weight[o * self.inputs..(o + 1) * self.inputs];
                let z = self.bias[o] + row.iter().zip(x).map(|(w, x)| w * x).sum::<f32>();
                match self.activation {
                    Activation::Tanh => z.tanh(),
                    Activation::Identity => z,
                }
            })
            .collect()
    }
}

/// A stack of dense layers.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

impl Mlp {
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut h = x.to_vec();
        for l in &self.layers {
            h = l.forward(&h);
        }
        h
    }
    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }
    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }
}

/// Affine normaliser with clipping.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub inv_std: Vec<f32>,
    pub clip: f32,
}

impl Normalizer {
    pub fn identity(n: usize) -> Self {
        Self {
            mean: vec![0.0; n],
            inv_std: vec![1.0; n],
            clip: 10.0,
        }
    }
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(&self.mean)
            .zip(&self.inv_std)
            .map(|((x, m), s)| ((x - m) * s).clamp(-self.clip, self.clip))
            .collect()
    }
}

/// The four architectures of docs/DESIGN.md §8. Branch vectors are indexed like
/// [`ActorNetwork::tasks`].
#[derive(Debug, Clone, PartialEq)]
pub enum ActorArch {
    /// The paper's: shared encoder on the shared obs; task encoder k on
    /// `[shared embedding | task obs k]`; shared actor on `[shared emb | task emb]`.
    Mtrl {
        shared: Mlp,
        task: Vec<Mlp>,
        actor: Mlp,
    },
    /// MTRL-Actor: encoder k on `[shared obs | task obs k]`; shared actor on its embedding.
    Actor { encoders: Vec<Mlp>, actor: Mlp },
    /// MTRL-Separate: shared encoder on the shared obs, task encoder k on task obs k alone;
    /// shared actor on `[shared emb | task emb]`.
    Separate {
        shared: Mlp,
        task: Vec<Mlp>,
        actor: Mlp,
    },
    /// Single-task policies side by side: actor k on `[shared obs | task obs k]`.
    Single { actors: Vec<Mlp> },
}

impl ActorArch {
    pub fn name(&self) -> &'static str {
        match self {
            ActorArch::Mtrl { .. } => "mtrl",
            ActorArch::Actor { .. } => "actor",
            ActorArch::Separate { .. } => "separate",
            ActorArch::Single { .. } => "single",
        }
    }
}

/// The whole deployable actor: architecture, normalisers, the tasks it knows.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorNetwork {
    pub arch: ActorArch,
    /// Tasks in one-hot order. Always the [`N_TASKS`] learned tasks in [`TaskKind::LEARNED`]
    /// order; a policy trained on fewer tasks still carries all slots (untrained branches).
    pub tasks: Vec<TaskKind>,
    pub shared_norm: Normalizer,
    /// Per task, over its own task observation (its own width).
    pub task_norm: Vec<Normalizer>,
}

impl ActorNetwork {
    /// Reference forward pass (scalar, allocating; for tests and the exporter's self-check):
    /// one policy input row of [`INPUT_WIDTH`] to the action in [-1, 1]^4.
    pub fn forward(&self, row: &[f32]) -> [f32; ACTION_DIM] {
        assert_eq!(row.len(), INPUT_WIDTH, "policy input width");
        let shared = self.shared_norm.apply(&row[..SHARED_OBS]);
        let onehot = &row[SHARED_OBS + MAX_TASK_OBS..];
        let task_obs = |k: usize| {
            let d = self.tasks[k].obs_dim();
            self.task_norm[k].apply(&row[SHARED_OBS..SHARED_OBS + d])
        };
        let cat = |a: &[f32], b: &[f32]| [a, b].concat();
        let routed = |f: &dyn Fn(usize) -> Vec<f32>| {
            let mut acc: Vec<f32> = Vec::new();
            for (k, &w) in onehot.iter().enumerate() {
                let y = f(k);
                if acc.is_empty() {
                    acc = vec![0.0; y.len()];
                }
                for (a, y) in acc.iter_mut().zip(y) {
                    *a += w * y;
                }
            }
            acc
        };
        let out = match &self.arch {
            ActorArch::Mtrl {
                shared: s,
                task,
                actor,
            } => {
                let se = s.forward(&shared);
                let te = routed(&|k| task[k].forward(&cat(&se, &task_obs(k))));
                actor.forward(&cat(&se, &te))
            }
            ActorArch::Actor { encoders, actor } => {
                let e = routed(&|k| encoders[k].forward(&cat(&shared, &task_obs(k))));
                actor.forward(&e)
            }
            ActorArch::Separate {
                shared: s,
                task,
                actor,
            } => {
                let se = s.forward(&shared);
                let te = routed(&|k| task[k].forward(&task_obs(k)));
                actor.forward(&cat(&se, &te))
            }
            ActorArch::Single { actors } => {
                routed(&|k| actors[k].forward(&cat(&shared, &task_obs(k))))
            }
        };
        [out[0], out[1], out[2], out[3]]
    }
}

/// The architecture names of docs/DESIGN.md §8, as `--arch` and the policy file spell them.
pub const ARCH_NAMES: [&str; 4] = ["mtrl", "actor", "separate", "single"];

impl ActorNetwork {
    /// A network with docs/DESIGN.md §8's layer sizes, seeded random weights and random
    /// (non-trivial) normalisers, for export round trips, tests and benches; never a policy to fly.
    /// Hidden layers are tanh, embeddings (encoder outputs) identity, the action layer tanh, so
    /// both activations reach the exporter. Unknown `arch` names are an error listing the four.
    pub fn random(arch: &str, seed: u64) -> crate::Result<Self> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut mlp = |widths: &[usize], last: Activation| {
            let layers = widths
                .windows(2)
                .enumerate()
                .map(|(i, w)| {
                    let (inputs, outputs) = (w[0], w[1]);
                    // Xavier-like scale keeps tanh units out of saturation, so the comparison
                    // against the exported graph exercises the non-linear range.
                    let a = (6.0 / (inputs + outputs) as f32).sqrt();
                    Dense {
                        inputs,
                        outputs,
                        weight: (0..inputs * outputs)
                            .map(|_| rng.random_range(-a..a))
                            .collect(),
                        bias: (0..outputs).map(|_| rng.random_range(-0.1..0.1)).collect(),
                        activation: if i + 2 == widths.len() {
                            last
                        } else {
                            Activation::Tanh
                        },
                    }
                })
                .collect();
            Mlp { layers }
        };
        let tasks = TaskKind::LEARNED.to_vec();
        let d = |k: usize| tasks[k].obs_dim();
        use Activation::{Identity, Tanh};
        let arch = match arch {
            "mtrl" => ActorArch::Mtrl {
                shared: mlp(&[SHARED_OBS, 128, 128, 32], Identity),
                task: (0..N_TASKS)
                    .map(|k| mlp(&[32 + d(k), 128, 128, 32], Identity))
                    .collect(),
                actor: mlp(&[64, 256, 256, ACTION_DIM], Tanh),
            },
            "actor" => ActorArch::Actor {
                encoders: (0..N_TASKS)
                    .map(|k| mlp(&[SHARED_OBS + d(k), 128, 128, 32], Identity))
                    .collect(),
                actor: mlp(&[32, 256, 256, ACTION_DIM], Tanh),
            },
            "separate" => ActorArch::Separate {
                shared: mlp(&[SHARED_OBS, 128, 128, 32], Identity),
                task: (0..N_TASKS)
                    .map(|k| mlp(&[d(k), 128, 128, 32], Identity))
                    .collect(),
                actor: mlp(&[64, 256, 256, ACTION_DIM], Tanh),
            },
            "single" => ActorArch::Single {
                actors: (0..N_TASKS)
                    .map(|k| mlp(&[SHARED_OBS + d(k), 256, 256, ACTION_DIM], Tanh))
                    .collect(),
            },
            other => anyhow::bail!(
                "unknown architecture {other:?}; allowed: {}",
                ARCH_NAMES.join(", ")
            ),
        };
        let mut norm = |n: usize| Normalizer {
            mean: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            inv_std: (0..n).map(|_| rng.random_range(0.2..2.0)).collect(),
            clip: 5.0,
        };
        let shared_norm = norm(SHARED_OBS);
        let task_norm = (0..N_TASKS).map(|k| norm(d(k))).collect();
        Ok(Self {
            arch,
            tasks,
            shared_norm,
            task_norm,
        })
    }
}
