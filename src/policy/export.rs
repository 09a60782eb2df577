//! Writing the policy file: an [`ActorNetwork`] and its [`PolicyMetadata`] as one ONNX model.
//!
//! The graph mirrors [`ActorNetwork::forward`] node for node, so tract and onnxruntime compute
//! what the training engine computes: `obs` is cut into its parts by `Slice`, each part is
//! normalised by `Sub`, `Mul`, `Clip` (the same `clamp((x - mean) * inv_std, -clip, clip)` in the
//! same f32 order), every dense layer is `Gemm` (transB = 1, the weights' own row-major
//! `[out][in]` layout) followed by `Tanh` where the layer has it, and the task routing evaluates
//! every task branch, multiplies each by its one-hot column and adds them up. Only opset-13
//! operators of the default domain that tract and onnxruntime both run are used.

use super::metadata::{PolicyMetadata, INPUT_NAME, OUTPUT_NAME};
use super::network::{
    Activation, ActorArch, ActorNetwork, Dense, Mlp, Normalizer, ACTION_DIM, INPUT_WIDTH,
    MAX_TASK_OBS, N_TASKS, SHARED_OBS,
};
use crate::tasks::TaskKind;
use anyhow::{bail, ensure, Context};
use prost::Message;
use std::path::Path;
use tract_onnx::pb;

/// ONNX IR version written: 8 (ONNX 1.10+), which opset 13 requires at least and every current
/// onnx checker, onnxruntime and tract accept.
pub const IR_VERSION: i64 = 8;
/// Default-domain operator set of the graph.
pub const OPSET: i64 = 13;
/// Name of the symbolic batch dimension of `obs` and `action`.
pub const BATCH_DIM: &str = "batch";

/// Write `net` with `meta` to `path` as an ONNX file (see [`model_proto`]).
pub fn write(path: &Path, net: &ActorNetwork, meta: &PolicyMetadata) -> crate::Result<()> {
    let bytes = encode(&model_proto(net, meta)?);
    std::fs::write(path, bytes).with_context(|| format!("writing policy file {}", path.display()))
}

/// Serialise a model to the bytes of an `.onnx` file.
pub fn encode(model: &pb::ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}

/// The ONNX model of `net` with `meta` as `metadata_props`. Refuses a network whose shapes do
/// not fit the policy input layout or each other, non-finite weights or normalisers, and
/// metadata that disagrees with the network (architecture, task list, format).
pub fn model_proto(net: &ActorNetwork, meta: &PolicyMetadata) -> crate::Result<pb::ModelProto> {
    check_network(net)?;
    check_metadata_fits(net, meta)?;
    let mut g = GraphBuilder::default();
    let inputs = GraphInputs::new(&mut g, net);
    let out = actor_graph(&mut g, net, &inputs);
    g.node("Identity", &[&out], OUTPUT_NAME, vec![], Some(OUTPUT_NAME));
    Ok(model_of(g, net, meta))
}

/// The metadata describes this network: its architecture, its task slots, the policy input and
/// output widths.
fn check_metadata_fits(net: &ActorNetwork, meta: &PolicyMetadata) -> crate::Result<()> {
    ensure!(
        meta.provenance.architecture == net.arch.name(),
        "metadata names architecture {:?} but the network is {:?}",
        meta.provenance.architecture,
        net.arch.name()
    );
    let meta_tasks: Vec<TaskKind> = meta.tasks.iter().map(|t| t.task).collect();
    ensure!(
        meta_tasks == net.tasks,
        "metadata lists tasks {meta_tasks:?} but the network's one-hot slots are {:?}",
        net.tasks
    );
    ensure!(
        meta.input_width() == INPUT_WIDTH && meta.output_width() == ACTION_DIM,
        "metadata declares input width {} and output width {}; the graph has {INPUT_WIDTH} and \
         {ACTION_DIM}",
        meta.input_width(),
        meta.output_width()
    );
    Ok(())
}

/// The graph's view of `obs`: the normalised shared part, each task's normalised part (its own
/// width) and the one-hot columns, by task slot.
struct GraphInputs {
    shared: String,
    task_obs: Vec<String>,
    onehot: Vec<String>,
}

impl GraphInputs {
    fn new(g: &mut GraphBuilder, net: &ActorNetwork) -> Self {
        let obs = INPUT_NAME.to_string();
        let shared_raw = g.slice(&obs, 0, SHARED_OBS, "shared_obs");
        let shared = g.normalize(&shared_raw, &net.shared_norm, "norm.shared");
        let task_obs: Vec<String> = net
            .tasks
            .iter()
            .enumerate()
            .map(|(k, t)| {
                let raw = g.slice(
                    &obs,
                    SHARED_OBS,
                    SHARED_OBS + t.obs_dim(),
                    &format!("task_obs.{t}"),
                );
                g.normalize(&raw, &net.task_norm[k], &format!("norm.{t}"))
            })
            .collect();
        let onehot: Vec<String> = (0..N_TASKS)
            .map(|k| {
                let at = SHARED_OBS + MAX_TASK_OBS + k;
                g.slice(&obs, at, at + 1, &format!("onehot.{}", net.tasks[k]))
            })
            .collect();
        Self {
            shared,
            task_obs,
            onehot,
        }
    }
}

/// The architecture's nodes from the inputs to the action; returns the action's value name.
fn actor_graph(g: &mut GraphBuilder, net: &ActorNetwork, inputs: &GraphInputs) -> String {
    let GraphInputs {
        shared,
        task_obs,
        onehot,
    } = inputs;
    let name = |k: usize, part: &str| format!("{part}.{}", net.tasks[k]);

    match &net.arch {
        ActorArch::Mtrl {
            shared: s,
            task,
            actor,
        } => {
            let se = g.mlp(shared, s, "shared_encoder");
            let branches: Vec<String> = (0..N_TASKS)
                .map(|k| {
                    let x = g.concat(&se, &task_obs[k], &name(k, "task_encoder_in"));
                    g.mlp(&x, &task[k], &name(k, "task_encoder"))
                })
                .collect();
            let te = g.route(&branches, onehot, "task_embedding");
            let x = g.concat(&se, &te, "actor_in");
            g.mlp(&x, actor, "actor")
        }
        ActorArch::Actor { encoders, actor } => {
            let branches: Vec<String> = (0..N_TASKS)
                .map(|k| {
                    let x = g.concat(shared, &task_obs[k], &name(k, "encoder_in"));
                    g.mlp(&x, &encoders[k], &name(k, "encoder"))
                })
                .collect();
            let e = g.route(&branches, onehot, "embedding");
            g.mlp(&e, actor, "actor")
        }
        ActorArch::Separate {
            shared: s,
            task,
            actor,
        } => {
            let se = g.mlp(shared, s, "shared_encoder");
            let branches: Vec<String> = (0..N_TASKS)
                .map(|k| g.mlp(&task_obs[k], &task[k], &name(k, "task_encoder")))
                .collect();
            let te = g.route(&branches, onehot, "task_embedding");
            let x = g.concat(&se, &te, "actor_in");
            g.mlp(&x, actor, "actor")
        }
        ActorArch::Single { actors } => {
            let branches: Vec<String> = (0..N_TASKS)
                .map(|k| {
                    let x = g.concat(shared, &task_obs[k], &name(k, "actor_in"));
                    g.mlp(&x, &actors[k], &name(k, "actor"))
                })
                .collect();
            g.route(&branches, onehot, "action_routed")
        }
    }
}

/// The model around the finished graph: IR version, opset, producer, and `meta` as
/// `metadata_props`.
fn model_of(g: GraphBuilder, net: &ActorNetwork, meta: &PolicyMetadata) -> pb::ModelProto {
    let graph = pb::GraphProto {
        name: format!("quadpilot_{}_actor", net.arch.name()),
        node: g.nodes,
        initializer: g.initializers,
        input: vec![value_info(INPUT_NAME, INPUT_WIDTH)],
        output: vec![value_info(OUTPUT_NAME, ACTION_DIM)],
        ..Default::default()
    };
    pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "quadpilot".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!(
            "quadpilot multi-task actor ({}): obs [batch, {INPUT_WIDTH}] raw observations -> \
             action [batch, {ACTION_DIM}] in [-1, 1]. See docs/POLICY_FILE.md.",
            net.arch.name()
        ),
        graph: Some(graph),
        metadata_props: meta
            .to_props()
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto { key, value })
            .collect(),
        ..Default::default()
    }
}

/// A float tensor `[batch, width]` with a symbolic batch.
fn value_info(name: &str, width: usize) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    let dim = |v| Dimension {
        value: Some(v),
        ..Default::default()
    };
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: vec![
                        dim(Value::DimParam(BATCH_DIM.into())),
                        dim(Value::DimValue(width as i64)),
                    ],
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// Structural and numerical checks of the network before any node is written, so a bad
/// network fails here with a message rather than as an opaque graph error in the loader.
pub fn check_network(net: &ActorNetwork) -> crate::Result<()> {
    ensure!(
        net.tasks == TaskKind::LEARNED,
        "the network's task slots are {:?}; a policy carries all learned tasks in one-hot order \
         {:?}",
        net.tasks,
        TaskKind::LEARNED
    );
    check_norm(&net.shared_norm, SHARED_OBS, "shared normaliser")?;
    ensure!(
        net.task_norm.len() == N_TASKS,
        "{} task normalisers, expected {N_TASKS}",
        net.task_norm.len()
    );
    for (k, t) in net.tasks.iter().enumerate() {
        check_norm(&net.task_norm[k], t.obs_dim(), &format!("{t} normaliser"))?;
    }
    let d = |k: usize| net.tasks[k].obs_dim();
    let branches = |what: &str, v: &[Mlp], input: &dyn Fn(usize) -> usize| {
        ensure!(
            v.len() == N_TASKS,
            "{} {what}s, expected one per task ({N_TASKS})",
            v.len()
        );
        let mut out = None;
        for (k, m) in v.iter().enumerate() {
            let o = check_mlp(m, input(k), &format!("{what} {}", net.tasks[k]))?;
            ensure!(
                out.is_none_or(|w| w == o),
                "{what}s of different tasks have different output widths"
            );
            out = Some(o);
        }
        Ok(out.unwrap_or(0))
    };
    match &net.arch {
        ActorArch::Mtrl {
            shared,
            task,
            actor,
        } => {
            let se = check_mlp(shared, SHARED_OBS, "shared encoder")?;
            let te = branches("task encoder", task, &|k| se + d(k))?;
            ensure!(
                check_mlp(actor, se + te, "actor")? == ACTION_DIM,
                "actor output width"
            );
        }
        ActorArch::Actor { encoders, actor } => {
            let e = branches("encoder", encoders, &|k| SHARED_OBS + d(k))?;
            ensure!(
                check_mlp(actor, e, "actor")? == ACTION_DIM,
                "actor output width"
            );
        }
        ActorArch::Separate {
            shared,
            task,
            actor,
        } => {
            let se = check_mlp(shared, SHARED_OBS, "shared encoder")?;
            let te = branches("task encoder", task, &d)?;
            ensure!(
                check_mlp(actor, se + te, "actor")? == ACTION_DIM,
                "actor output width"
            );
        }
        ActorArch::Single { actors } => {
            let o = branches("actor", actors, &|k| SHARED_OBS + d(k))?;
            ensure!(
                o == ACTION_DIM,
                "actor output width {o}, expected {ACTION_DIM}"
            );
        }
    }
    Ok(())
}

fn check_norm(n: &Normalizer, width: usize, what: &str) -> crate::Result<()> {
    ensure!(
        n.mean.len() == width && n.inv_std.len() == width,
        "{what}: {} means and {} inverse deviations, expected {width} each",
        n.mean.len(),
        n.inv_std.len()
    );
    ensure!(
        n.clip.is_finite() && n.clip > 0.0,
        "{what}: clip {} must be finite and positive",
        n.clip
    );
    finite(&n.mean, &format!("{what} mean"))?;
    finite(&n.inv_std, &format!("{what} inv_std"))
}

/// Checks the layer chain and returns the output width.
fn check_mlp(m: &Mlp, inputs: usize, what: &str) -> crate::Result<usize> {
    ensure!(!m.layers.is_empty(), "{what} has no layers");
    let mut width = inputs;
    for (i, l) in m.layers.iter().enumerate() {
        ensure!(
            l.inputs == width,
            "{what} layer {i} takes {} inputs, but {width} arrive",
            l.inputs
        );
        ensure!(
            l.outputs > 0 && l.weight.len() == l.inputs * l.outputs && l.bias.len() == l.outputs,
            "{what} layer {i}: {} weights and {} biases do not fit {} x {}",
            l.weight.len(),
            l.bias.len(),
            l.outputs,
            l.inputs
        );
        finite(&l.weight, &format!("{what} layer {i} weight"))?;
        finite(&l.bias, &format!("{what} layer {i} bias"))?;
        width = l.outputs;
    }
    Ok(width)
}

fn finite(xs: &[f32], what: &str) -> crate::Result<()> {
    if let Some((i, x)) = xs.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        bail!("{what} element {i} is {x}; policy weights must be finite");
    }
    Ok(())
}

/// Accumulates nodes and initializers with unique, readable names.
#[derive(Default)]
struct GraphBuilder {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
}

impl GraphBuilder {
    /// Adds a node named `name` whose single output is `output` (default: `name`).
    fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        name: &str,
        attribute: Vec<pb::AttributeProto>,
        output: Option<&str>,
    ) -> String {
        let out = output.unwrap_or(name).to_string();
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name: name.into(),
            op_type: op.into(),
            attribute,
            ..Default::default()
        });
        out
    }

    fn f32_tensor(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        self.initializers.push(pb::TensorProto {
            name: name.into(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: pb::tensor_proto::DataType::Float as i32,
            raw_data: data.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        });
        name.into()
    }

    fn i64_tensor(&mut self, name: &str, data: &[i64]) -> String {
        self.initializers.push(pb::TensorProto {
            name: name.into(),
            dims: vec![data.len() as i64],
            data_type: pb::tensor_proto::DataType::Int64 as i32,
            raw_data: data.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        });
        name.into()
    }

    /// Columns `start..end` of a `[batch, n]` tensor.
    fn slice(&mut self, x: &str, start: usize, end: usize, name: &str) -> String {
        let s = self.i64_tensor(&format!("{name}.starts"), &[start as i64]);
        let e = self.i64_tensor(&format!("{name}.ends"), &[end as i64]);
        let a = self.i64_tensor(&format!("{name}.axes"), &[1]);
        self.node("Slice", &[x, &s, &e, &a], name, vec![], None)
    }

    fn normalize(&mut self, x: &str, n: &Normalizer, name: &str) -> String {
        let width = n.mean.len();
        let mean = self.f32_tensor(&format!("{name}.mean"), &[width], &n.mean);
        let inv_std = self.f32_tensor(&format!("{name}.inv_std"), &[width], &n.inv_std);
        let lo = self.f32_tensor(&format!("{name}.clip_min"), &[], &[-n.clip]);
        let hi = self.f32_tensor(&format!("{name}.clip_max"), &[], &[n.clip]);
        let centred = self.node("Sub", &[x, &mean], &format!("{name}.centred"), vec![], None);
        let scaled = self.node(
            "Mul",
            &[&centred, &inv_std],
            &format!("{name}.scaled"),
            vec![],
            None,
        );
        self.node("Clip", &[&scaled, &lo, &hi], name, vec![], None)
    }

    fn dense(&mut self, x: &str, l: &Dense, name: &str) -> String {
        let w = self.f32_tensor(&format!("{name}.weight"), &[l.outputs, l.inputs], &l.weight);
        let b = self.f32_tensor(&format!("{name}.bias"), &[l.outputs], &l.bias);
        let trans_b = pb::AttributeProto {
            name: "transB".into(),
            r#type: pb::attribute_proto::AttributeType::Int as i32,
            i: 1,
            ..Default::default()
        };
        let gemm_name = match l.activation {
            Activation::Tanh => format!("{name}.linear"),
            Activation::Identity => name.to_string(),
        };
        let z = self.node("Gemm", &[x, &w, &b], &gemm_name, vec![trans_b], None);
        match l.activation {
            Activation::Tanh => self.node("Tanh", &[&z], name, vec![], None),
            Activation::Identity => z,
        }
    }

    fn mlp(&mut self, x: &str, m: &Mlp, name: &str) -> String {
        let mut h = x.to_string();
        for (i, l) in m.layers.iter().enumerate() {
            h = self.dense(&h, l, &format!("{name}.{i}"));
        }
        h
    }

    fn concat(&mut self, a: &str, b: &str, name: &str) -> String {
        let axis = pb::AttributeProto {
            name: "axis".into(),
            r#type: pb::attribute_proto::AttributeType::Int as i32,
            i: 1,
            ..Default::default()
        };
        self.node("Concat", &[a, b], name, vec![axis], None)
    }

    /// `sum_k onehot_k * branch_k`, summed in task order as the reference forward pass does.
    fn route(&mut self, branches: &[String], onehot: &[String], name: &str) -> String {
        let mut acc: Option<String> = None;
        for (k, (y, w)) in branches.iter().zip(onehot).enumerate() {
            let weighted = self.node("Mul", &[y, w], &format!("{name}.weighted{k}"), vec![], None);
            acc = Some(match acc {
                None => weighted,
                Some(a) => self.node(
                    "Add",
                    &[&a, &weighted],
                    &format!("{name}.sum{k}"),
                    vec![],
                    None,
                ),
            });
        }
        // N_TASKS > 0, so there is a sum; an empty name would be a graph tract refuses to load.
        acc.unwrap_or_default()
    }
}
