//! The paper's networks as trainable modules: the actor path of each architecture of docs/DESIGN.md
//! §8, one critic per task, the per-task log-std, and the conversion to the deployable
//! `policy::network::ActorNetwork`.
//!
//! Widths (docs/DESIGN.md §8, paper section Training Configurations):
//! - `mtrl`: shared encoder 19->128->128->32; task encoder k on `[shared emb 32 | task obs k]`
//!   ->128->128->32; shared actor on `[shared emb | task emb]` 64->256->256->4 (tanh out).
//! - `actor`: encoder k on `[shared obs 19 | task obs k]` ->128->128->64; the shared actor on
//!   that 64 is the same 64->256->256->4 network as `mtrl`'s, so the baseline differs from the
//!   paper's method only in what is shared (its per-task encoder replaces both of `mtrl`'s
//!   encoders and delivers their combined 64-wide embedding).
//! - `separate`: like `mtrl`, but task encoder k sees only task obs k (d_k->128->128->32).
//! - `single`: actor k on `[shared obs | task obs k]` ->256->256->4, nothing shared.
//! - critics (all archs): critic k on `[shared obs | task obs k]` ->256->256->1, no shared
//!   encoder (the paper follows Andrychowicz et al. in not sharing the policy's encoder).
//!
//! Hidden activations tanh; value output identity.
//!
//! Batches are grouped by task: rows of task k form the contiguous segment `segments[k]`, so
//! each task branch runs as a dense matrix product over its segment, and shared modules over
//! all rows. Inputs arrive normalised in the workspace (`Workspace::x`, `[shared 19 | task obs
//! k | zero padding]`, 43 wide).

use super::dense::{Activation, InputGrad, MlpBuffers, MlpSpec};
use super::init::{orthogonal, Rng};
use super::matmul::{View, ViewMut};
use super::normalize::ObsNormalizer;
use crate::policy::network::{
    self, ActorArch, ActorNetwork, ACTION_DIM, MAX_TASK_OBS, N_TASKS, SHARED_OBS,
};
use crate::tasks::TaskKind;
use std::fmt;
use std::ops::Range;
use std::str::FromStr;

/// Width of a normalised input row in the workspace: `[shared | task obs padded]`.
pub const OBS_WIDTH: usize = SHARED_OBS + MAX_TASK_OBS;

/// Columns `c0..c0 + cols` of the normalised inputs `x` (`[row][OBS_WIDTH]`) over rows `s`.
/// Task k's network `nets[k]`, on `[shared obs | task obs k]`, backward over task k's rows
/// (its parameter gradients added into `grad`).
fn backward_per_task(
    p: &[f32],
    nets: &[MlpSpec],
    x: &[f32],
    bufs: &mut MlpBuffers,
    seg: &Segments,
    grad: &mut [f32],
) {
    for (k, s) in seg.iter().enumerate() {
        if let (false, Some(net)) = (s.is_empty(), nets.get(k)) {
            let d = task_obs_dim(k);
            net.backward(
                p,
                grad,
                obs_view(x, s, 0, SHARED_OBS + d),
                bufs,
                s.start,
                None,
            );
        }
    }
}

fn obs_view<'a>(x: &'a [f32], s: &Range<usize>, c0: usize, cols: usize) -> View<'a> {
    View::strided(&x[s.start * OBS_WIDTH + c0..], s.len(), cols, OBS_WIDTH)
}
/// Shared and task embedding width (paper: 32 each, 64 together).
pub const EMBED: usize = 32;
/// Hidden width of the encoders.
pub const ENCODER_HIDDEN: usize = 128;
/// Hidden width of the actor and of the critics.
pub const HEAD_HIDDEN: usize = 256;

/// The architectures of docs/DESIGN.md §8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    Mtrl,
    Actor,
    Separate,
    Single,
}

impl Arch {
    pub const ALL: [Arch; 4] = [Arch::Mtrl, Arch::Actor, Arch::Separate, Arch::Single];

    pub fn name(self) -> &'static str {
        match self {
            Arch::Mtrl => "mtrl",
            Arch::Actor => "actor",
            Arch::Separate => "separate",
            Arch::Single => "single",
        }
    }
}

impl fmt::Display for Arch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Arch {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Arch::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                format!("unknown architecture {s:?}; allowed: mtrl, actor, separate, single")
            })
    }
}

/// Observation width of task slot `k`.
pub fn task_obs_dim(k: usize) -> usize {
    TaskKind::LEARNED[k].obs_dim()
}

/// Where every module's parameters sit in the flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// `mtrl`, `separate`: the shared encoder.
    pub shared: Option<MlpSpec>,
    /// Per-task encoders (`mtrl`, `actor`, `separate`), empty for `single`.
    pub task: Vec<MlpSpec>,
    /// One shared actor, or one per task (`single`).
    pub actor: Vec<MlpSpec>,
    /// One critic per task.
    pub critic: Vec<MlpSpec>,
    /// Offset of the log-std, `[N_TASKS][ACTION_DIM]`.
    pub log_std: usize,
    /// Total number of parameters.
    pub len: usize,
}

impl Layout {
    pub fn new(arch: Arch) -> Self {
        let mut o = 0;
        let enc = [ENCODER_HIDDEN, ENCODER_HIDDEN];
        let mlp = |input: usize, hidden: &[usize], out: usize, act: Activation, o: &mut usize| {
            let mut w = vec![input];
            w.extend_from_slice(hidden);
            w.push(out);
            MlpSpec::allocate(&w, act, o)
        };
        let head = [HEAD_HIDDEN, HEAD_HIDDEN];
        let tanh = Activation::Tanh;
        let (shared, task, actor) = match arch {
            Arch::Mtrl | Arch::Separate => {
                let shared = mlp(SHARED_OBS, &enc, EMBED, tanh, &mut o);
                let task = (0..N_TASKS)
                    .map(|k| {
                        let input = task_obs_dim(k) + if arch == Arch::Mtrl { EMBED } else { 0 };
                        mlp(input, &enc, EMBED, tanh, &mut o)
                    })
                    .collect();
                let actor = vec![mlp(2 * EMBED, &head, ACTION_DIM, tanh, &mut o)];
                (Some(shared), task, actor)
            }
            Arch::Actor => {
                let task = (0..N_TASKS)
                    .map(|k| mlp(SHARED_OBS + task_obs_dim(k), &enc, 2 * EMBED, tanh, &mut o))
                    .collect();
                let actor = vec![mlp(2 * EMBED, &head, ACTION_DIM, tanh, &mut o)];
                (None, task, actor)
            }
            Arch::Single => {
                let actor = (0..N_TASKS)
                    .map(|k| {
                        mlp(
                            SHARED_OBS + task_obs_dim(k),
                            &head,
                            ACTION_DIM,
                            tanh,
                            &mut o,
                        )
                    })
                    .collect();
                (None, Vec::new(), actor)
            }
        };
        let critic = (0..N_TASKS)
            .map(|k| {
                mlp(
                    SHARED_OBS + task_obs_dim(k),
                    &head,
                    1,
                    Activation::Identity,
                    &mut o,
                )
            })
            .collect();
        let log_std = o;
        o += N_TASKS * ACTION_DIM;
        Self {
            shared,
            task,
            actor,
            critic,
            log_std,
            len: o,
        }
    }

    /// Every MLP with the gain its output layer is initialised with.
    fn mlps(&self) -> Vec<(&MlpSpec, f64)> {
        let hidden_out = std::f64::consts::SQRT_2;
        let mut v: Vec<(&MlpSpec, f64)> = Vec::new();
        v.extend(self.shared.iter().map(|m| (m, hidden_out)));
        v.extend(self.task.iter().map(|m| (m, hidden_out)));
        v.extend(self.actor.iter().map(|m| (m, 0.01)));
        v.extend(self.critic.iter().map(|m| (m, 1.0)));
        v
    }
}

/// Which heads a forward pass computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Heads {
    pub actor: bool,
    pub critic: bool,
}

impl Heads {
    pub const BOTH: Heads = Heads {
        actor: true,
        critic: true,
    };
    pub const ACTOR: Heads = Heads {
        actor: true,
        critic: false,
    };
    pub const CRITIC: Heads = Heads {
        actor: false,
        critic: true,
    };
}

/// Row ranges of the tasks in a batch grouped by task (`segments[k]` may be empty).
pub type Segments = [Range<usize>; N_TASKS];

/// Trainable actor-critic: architecture, layout and the flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorCritic {
    pub arch: Arch,
    pub layout: Layout,
    pub params: Vec<f32>,
}

impl ActorCritic {
    /// Orthogonal initialisation as in CleanRL: hidden layers gain sqrt 2, actor output 0.01,
    /// critic output 1, biases 0; log-std `init_log_std` for every task and action.
    pub fn new(arch: Arch, init_log_std: f32, seed: u64) -> Self {
        let layout = Layout::new(arch);
        let mut params = vec![0.0f32; layout.len];
        let mut rng = Rng::new(seed);
        for (mlp, out_gain) in layout.mlps() {
            let last = mlp.layers.len() - 1;
            for (i, l) in mlp.layers.iter().enumerate() {
                let gain = if i == last {
                    out_gain
                } else {
                    std::f64::consts::SQRT_2
                };
                let w = &mut params[l.weight..l.weight + l.inputs * l.outputs];
                orthogonal(w, l.outputs, l.inputs, gain, &mut rng);
            }
        }
        params[layout.log_std..layout.log_std + N_TASKS * ACTION_DIM].fill(init_log_std);
        Self {
            arch,
            layout,
            params,
        }
    }

    /// Set the output bias of every actor so the untrained policy's mean action is `action`
    /// (component-wise, inside (-1, 1)): starting at hover thrust instead of half thrust
    /// spares PPO millions of samples of flying out of the arena.
    pub fn set_mean_action(&mut self, action: [f32; ACTION_DIM]) {
        for mlp in &self.layout.actor {
            let last = mlp.layers.last().expect("actor has layers");
            for (k, a) in action.iter().enumerate() {
                self.params[last.bias + k] = a.clamp(-0.999, 0.999).atanh();
            }
        }
    }

    /// The log-std of task `k`.
    pub fn log_std(&self, k: usize) -> &[f32] {
        let o = self.layout.log_std + k * ACTION_DIM;
        &self.params[o..o + ACTION_DIM]
    }

    /// A workspace for chunks of up to `capacity` rows (`with_grads` for training).
    pub fn workspace(&self, capacity: usize, with_grads: bool) -> Workspace {
        let l = &self.layout;
        let stage = |m: Option<&MlpSpec>| {
            m.map_or_else(MlpBuffers::default, |m| {
                MlpBuffers::new(&m.widths(), capacity, with_grads)
            })
        };
        Workspace {
            capacity,
            x: vec![0.0; capacity * OBS_WIDTH],
            tin: if self.arch == Arch::Mtrl {
                vec![0.0; capacity * TIN_LD]
            } else {
                Vec::new()
            },
            ain: if matches!(self.arch, Arch::Mtrl | Arch::Separate) {
                vec![0.0; capacity * 2 * EMBED]
            } else {
                Vec::new()
            },
            shared: stage(l.shared.as_ref()),
            task: stage(l.task.first()),
            actor: stage(l.actor.first()),
            critic: stage(l.critic.first()),
        }
    }

    /// Forward pass over the first `rows` rows of `ws.x`, grouped by `seg`. Afterwards the
    /// action means are `ws.mean(..)` and the values `ws.value(..)`.
    pub fn forward(&self, ws: &mut Workspace, rows: usize, seg: &Segments, heads: Heads) {
        assert!(rows <= ws.capacity, "chunk larger than the workspace");
        let p = &self.params;
        let l = &self.layout;
        let x = &ws.x;
        // Columns `c0..c0 + cols` of the normalised input, rows of segment `s`.
        let xin = |s: &Range<usize>, c0: usize, cols: usize| {
            View::strided(&x[s.start * OBS_WIDTH + c0..], s.len(), cols, OBS_WIDTH)
        };
        let all = 0..rows;
        if heads.actor {
            if let Some(shared) = &l.shared {
                shared.forward(p, xin(&all, 0, SHARED_OBS), &mut ws.shared, 0);
            }
            for (k, s) in seg.iter().enumerate() {
                if s.is_empty() {
                    continue;
                }
                let d = task_obs_dim(k);
                match self.arch {
                    Arch::Mtrl => {
                        let se = ws.shared.output(0, rows);
                        for r in s.clone() {
                            let t = &mut ws.tin[r * TIN_LD..r * TIN_LD + EMBED + d];
                            t[..EMBED].copy_from_slice(&se[r * EMBED..(r + 1) * EMBED]);
                            t[EMBED..].copy_from_slice(
                                &x[r * OBS_WIDTH + SHARED_OBS..r * OBS_WIDTH + SHARED_OBS + d],
                            );
                        }
                        let tin =
                            View::strided(&ws.tin[s.start * TIN_LD..], s.len(), EMBED + d, TIN_LD);
                        l.task[k].forward(p, tin, &mut ws.task, s.start);
                    }
                    Arch::Actor => {
                        l.task[k].forward(p, xin(s, 0, SHARED_OBS + d), &mut ws.task, s.start)
                    }
                    Arch::Separate => {
                        l.task[k].forward(p, xin(s, SHARED_OBS, d), &mut ws.task, s.start)
                    }
                    Arch::Single => {
                        l.actor[k].forward(p, xin(s, 0, SHARED_OBS + d), &mut ws.actor, s.start)
                    }
                }
            }
            match self.arch {
                Arch::Mtrl | Arch::Separate => {
                    let se = ws.shared.output(0, rows);
                    let te = ws.task.output(0, rows);
                    for r in 0..rows {
                        let a = &mut ws.ain[r * 2 * EMBED..(r + 1) * 2 * EMBED];
                        a[..EMBED].copy_from_slice(&se[r * EMBED..(r + 1) * EMBED]);
                        a[EMBED..].copy_from_slice(&te[r * EMBED..(r + 1) * EMBED]);
                    }
                    let ain = View::new(&ws.ain[..rows * 2 * EMBED], rows, 2 * EMBED);
                    l.actor[0].forward(p, ain, &mut ws.actor, 0);
                }
                Arch::Actor => {
                    let e = View::new(ws.task.output(0, rows), rows, 2 * EMBED);
                    l.actor[0].forward(p, e, &mut ws.actor, 0);
                }
                Arch::Single => {}
            }
        }
        if heads.critic {
            for (k, s) in seg.iter().enumerate() {
                if !s.is_empty() {
                    let d = task_obs_dim(k);
                    l.critic[k].forward(p, xin(s, 0, SHARED_OBS + d), &mut ws.critic, s.start);
                }
            }
        }
    }

    /// Backward pass after [`forward`](Self::forward) with both heads: expects the loss
    /// gradients w.r.t. the means in `ws.mean_grad_mut(..)` and w.r.t. the values in
    /// `ws.value_grad_mut(..)`; adds the parameter gradients (except the log-std's, which the
    /// loss adds itself) into `grad`.
    pub fn backward(&self, ws: &mut Workspace, rows: usize, seg: &Segments, grad: &mut [f32]) {
        self.backward_critics(ws, seg, grad);
        match self.arch {
            Arch::Mtrl | Arch::Separate => self.backward_embedded_actor(ws, rows, seg, grad),
            Arch::Actor => self.backward_task_encoders_actor(ws, rows, seg, grad),
            Arch::Single => self.backward_single(ws, seg, grad),
        }
    }

    /// Each task's critic, on `[shared obs | task obs k]`, over its own rows.
    fn backward_critics(&self, ws: &mut Workspace, seg: &Segments, grad: &mut [f32]) {
        let nets = &self.layout.critic;
        backward_per_task(&self.params, nets, &ws.x, &mut ws.critic, seg, grad);
    }

    /// MTRL and MTRL-Separate: the actor on `[shared emb | task emb]`, then the task encoders
    /// (MTRL's on `[shared emb | task obs k]`, Separate's on task obs k alone), then the shared
    /// encoder with the gradient both sent its embedding.
    fn backward_embedded_actor(
        &self,
        ws: &mut Workspace,
        rows: usize,
        seg: &Segments,
        grad: &mut [f32],
    ) {
        let (p, l, x) = (&self.params, &self.layout, &ws.x);
        // Actor: its input gradient splits into the shared and the task embeddings'.
        let ain = View::new(&ws.ain[..rows * 2 * EMBED], rows, 2 * EMBED);
        let d_te = ViewMut::new(ws.task.output_grad_mut(0, rows), rows, EMBED);
        l.actor[0].backward(
            p,
            grad,
            ain,
            &mut ws.actor,
            0,
            Some(InputGrad {
                dst: d_te,
                c0: EMBED,
                accumulate: false,
            }),
        );
        // The shared embedding's gradient from the actor (columns 0..EMBED).
        let d_se = ViewMut::new(ws.shared.output_grad_mut(0, rows), rows, EMBED);
        let w = &l.actor[0].layers[0];
        super::matmul::input_grad(
            d_se,
            View::new(ws.actor.first_grad(0, rows), rows, w.outputs),
            w.weight(p),
            w.inputs,
            0,
            false,
        );
        for (k, s) in seg.iter().enumerate() {
            if s.is_empty() {
                continue;
            }
            let d = task_obs_dim(k);
            if self.arch == Arch::Mtrl {
                // ... plus, through task encoder k, from its `[shared emb | obs]` input.
                let tin = View::strided(&ws.tin[s.start * TIN_LD..], s.len(), EMBED + d, TIN_LD);
                let d_se = ViewMut::new(ws.shared.output_grad_mut(s.start, s.end), s.len(), EMBED);
                l.task[k].backward(
                    p,
                    grad,
                    tin,
                    &mut ws.task,
                    s.start,
                    Some(InputGrad {
                        dst: d_se,
                        c0: 0,
                        accumulate: true,
                    }),
                );
            } else {
                l.task[k].backward(
                    p,
                    grad,
                    obs_view(x, s, SHARED_OBS, d),
                    &mut ws.task,
                    s.start,
                    None,
                );
            }
        }
        if let Some(shared) = &l.shared {
            shared.backward(
                p,
                grad,
                obs_view(x, &(0..rows), 0, SHARED_OBS),
                &mut ws.shared,
                0,
                None,
            );
        }
    }

    /// MTRL-Actor: the shared actor on the task embedding, then task encoder k on
    /// `[shared obs | task obs k]` over its own rows.
    fn backward_task_encoders_actor(
        &self,
        ws: &mut Workspace,
        rows: usize,
        seg: &Segments,
        grad: &mut [f32],
    ) {
        let (p, l, x) = (&self.params, &self.layout, &ws.x);
        let (e, d_e) = ws.task.output_and_grad_mut(0, rows);
        l.actor[0].backward(
            p,
            grad,
            View::new(e, rows, 2 * EMBED),
            &mut ws.actor,
            0,
            Some(InputGrad {
                dst: ViewMut::new(d_e, rows, 2 * EMBED),
                c0: 0,
                accumulate: false,
            }),
        );
        for (k, s) in seg.iter().enumerate() {
            if !s.is_empty() {
                let d = task_obs_dim(k);
                l.task[k].backward(
                    p,
                    grad,
                    obs_view(x, s, 0, SHARED_OBS + d),
                    &mut ws.task,
                    s.start,
                    None,
                );
            }
        }
    }

    /// Single-task policies: actor k on `[shared obs | task obs k]` over its own rows.
    fn backward_single(&self, ws: &mut Workspace, seg: &Segments, grad: &mut [f32]) {
        let nets = &self.layout.actor;
        backward_per_task(&self.params, nets, &ws.x, &mut ws.actor, seg, grad);
    }

    /// Take the actor of `net` (a policy file's, `train --init-policy`): every actor layer's
    /// weights and biases, which must have this architecture's shapes and activations. The
    /// critics and the log-std keep what they have. The inverse of [`Self::to_actor_network`].
    pub fn load_actor(&mut self, net: &ActorNetwork) -> Result<(), String> {
        let l = &self.layout;
        let mut pairs: Vec<(&MlpSpec, &network::Mlp, String)> = Vec::new();
        let named = |what: &str, k: usize| format!("{what} {}", TaskKind::LEARNED[k].name());
        match (&net.arch, self.arch) {
            (
                ActorArch::Mtrl {
                    shared,
                    task,
                    actor,
                },
                Arch::Mtrl,
            )
            | (
                ActorArch::Separate {
                    shared,
                    task,
                    actor,
                },
                Arch::Separate,
            ) => {
                let s = l
                    .shared
                    .as_ref()
                    .ok_or("no shared encoder in this layout")?;
                pairs.push((s, shared, "shared encoder".into()));
                for (k, (spec, m)) in l.task.iter().zip(task).enumerate() {
                    pairs.push((spec, m, named("task encoder", k)));
                }
                pairs.push((&l.actor[0], actor, "actor".into()));
            }
            (ActorArch::Actor { encoders, actor }, Arch::Actor) => {
                for (k, (spec, m)) in l.task.iter().zip(encoders).enumerate() {
                    pairs.push((spec, m, named("encoder", k)));
                }
                pairs.push((&l.actor[0], actor, "actor".into()));
            }
            (ActorArch::Single { actors }, Arch::Single) => {
                for (k, (spec, m)) in l.actor.iter().zip(actors).enumerate() {
                    pairs.push((spec, m, named("actor", k)));
                }
            }
            (a, b) => {
                return Err(format!(
                    "the file's architecture is {}, this run's {}",
                    a.name(),
                    b.name()
                ))
            }
        }
        let mut writes: Vec<(usize, &[f32])> = Vec::new();
        for (spec, m, what) in &pairs {
            if spec.layers.len() != m.layers.len() {
                return Err(format!(
                    "{what}: {} layers in the file, {} here",
                    m.layers.len(),
                    spec.layers.len()
                ));
            }
            for (i, (ls, lm)) in spec.layers.iter().zip(&m.layers).enumerate() {
                if (ls.inputs, ls.outputs, ls.activation) != (lm.inputs, lm.outputs, lm.activation)
                {
                    return Err(format!(
                        "{what} layer {i}: {}->{} {:?} in the file, {}->{} {:?} here",
                        lm.inputs, lm.outputs, lm.activation, ls.inputs, ls.outputs, ls.activation
                    ));
                }
                writes.push((ls.weight, &lm.weight));
                writes.push((ls.bias, &lm.bias));
            }
        }
        for (at, values) in writes {
            self.params[at..at + values.len()].copy_from_slice(values);
        }
        Ok(())
    }

    /// The parameter ranges of the policy (encoders, actor, log-std), apart from the critics.
    pub fn actor_ranges(&self) -> [Range<usize>; 2] {
        let critic_start = self
            .layout
            .critic
            .iter()
            .flat_map(|m| m.layers.iter().map(|l| l.weight.min(l.bias)))
            .min()
            .unwrap_or(self.layout.log_std);
        [0..critic_start, self.layout.log_std..self.layout.len]
    }

    /// The deployable actor (means only) with the given frozen observation normalisers.
    pub fn to_actor_network(&self, norm: &ObsNormalizer) -> ActorNetwork {
        let p = &self.params;
        let export = |m: &MlpSpec| network::Mlp {
            layers: m
                .layers
                .iter()
                .map(|l| network::Dense {
                    inputs: l.inputs,
                    outputs: l.outputs,
                    weight: l.weight(p).to_vec(),
                    bias: l.bias(p).to_vec(),
                    activation: l.activation,
                })
                .collect(),
        };
        let l = &self.layout;
        let tasks = || l.task.iter().map(export).collect::<Vec<_>>();
        let arch = match self.arch {
            Arch::Mtrl => ActorArch::Mtrl {
                shared: export(l.shared.as_ref().expect("mtrl has a shared encoder")),
                task: tasks(),
                actor: export(&l.actor[0]),
            },
            Arch::Separate => ActorArch::Separate {
                shared: export(l.shared.as_ref().expect("separate has a shared encoder")),
                task: tasks(),
                actor: export(&l.actor[0]),
            },
            Arch::Actor => ActorArch::Actor {
                encoders: tasks(),
                actor: export(&l.actor[0]),
            },
            Arch::Single => ActorArch::Single {
                actors: l.actor.iter().map(export).collect(),
            },
        };
        ActorNetwork {
            arch,
            tasks: TaskKind::LEARNED.to_vec(),
            shared_norm: norm.frozen_shared.clone(),
            task_norm: norm.frozen_tasks.clone(),
        }
    }
}

/// Row stride of the `mtrl` task-encoder input `[shared emb | task obs k]`.
const TIN_LD: usize = EMBED + MAX_TASK_OBS;

/// Every buffer one thread needs for chunks of up to `capacity` rows, allocated once.
#[derive(Debug, Clone)]
pub struct Workspace {
    capacity: usize,
    /// Normalised inputs, `[capacity][OBS_WIDTH]`; the caller fills the first rows.
    pub x: Vec<f32>,
    tin: Vec<f32>,
    ain: Vec<f32>,
    shared: MlpBuffers,
    task: MlpBuffers,
    actor: MlpBuffers,
    critic: MlpBuffers,
}

impl Workspace {
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Action means of rows `r0..r1` (`[rows][ACTION_DIM]`).
    pub fn mean(&self, r0: usize, r1: usize) -> &[f32] {
        self.actor.output(r0, r1)
    }
    /// Values of rows `r0..r1`.
    pub fn value(&self, r0: usize, r1: usize) -> &[f32] {
        self.critic.output(r0, r1)
    }
    /// Means and, to be written, their loss gradients, rows `r0..r1`.
    pub fn mean_and_grad_mut(&mut self, r0: usize, r1: usize) -> (&[f32], &mut [f32]) {
        self.actor.output_and_grad_mut(r0, r1)
    }
    /// Values and, to be written, their loss gradients, rows `r0..r1`.
    pub fn value_and_grad_mut(&mut self, r0: usize, r1: usize) -> (&[f32], &mut [f32]) {
        self.critic.output_and_grad_mut(r0, r1)
    }
    /// Means, value and both gradient buffers at once (the loss head writes all of them).
    #[allow(clippy::type_complexity)]
    pub fn heads_mut(&mut self, rows: usize) -> (&[f32], &mut [f32], &[f32], &mut [f32]) {
        let (m, dm) = self.actor.output_and_grad_mut(0, rows);
        let (v, dv) = self.critic.output_and_grad_mut(0, rows);
        (m, dm, v, dv)
    }
}
