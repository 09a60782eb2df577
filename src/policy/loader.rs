//! The production policy: a policy file checked against this build and the vehicle config, then
//! run by tract.
//!
//! Everything that can be wrong with a file is found in [`OnnxPolicy::load`], before anything
//! flies: the bytes, the metadata (layouts, vehicle, action mapping, control rate), the graph's
//! declared input and output, non-finite weights, and whether tract can plan it. The batch-1
//! plan is built and optimised once; [`OnnxPolicy::act`] reuses it, tract's state and one input
//! tensor, and never blocks or panics. tract itself allocates each operator's output on every
//! run (108 small heap allocations per call for the paper's `mtrl` network, the same count every
//! call, nothing retained; measured in `tests/policy_onnx.rs`). Avoiding them would mean another
//! inference engine; docs/DESIGN.md §10 names tract.

use super::error::{PolicyFileError, Problem};
use super::metadata::{Expectations, PolicyMetadata, INPUT_NAME, OUTPUT_NAME};
use super::network::{pack_input, ACTION_DIM, INPUT_WIDTH, SHARED_OBS};
use crate::tasks::TaskKind;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::pb;
use tract_onnx::prelude::*;

type Plan = Arc<TypedRunnableModel>;

/// A loaded, checked policy file ready to run.
pub struct OnnxPolicy {
    path: PathBuf,
    meta: PolicyMetadata,
    state: TypedSimpleState,
    /// The one `[1, INPUT_WIDTH]` input tensor, refilled each call. Shared with tract only for
    /// the duration of a run, so it is exclusively ours (writable) between calls.
    input: Arc<Tensor>,
    /// Plan over a symbolic batch, for evaluating many rows at once.
    batch_plan: Plan,
}

impl std::fmt::Debug for OnnxPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxPolicy")
            .field("path", &self.path)
            .field("architecture", &self.meta.provenance.architecture)
            .finish_non_exhaustive()
    }
}

impl OnnxPolicy {
    /// Read, check and plan the policy file at `path`. Every refusal names what is wrong.
    // Loading runs once at start; a flat error is easier to match than a boxed one.
    #[allow(clippy::result_large_err)]
    pub fn load(path: &Path, expected: &Expectations) -> Result<Self, PolicyFileError> {
        let fail = |problem| PolicyFileError {
            path: path.to_path_buf(),
            problem,
        };
        let bytes = read_file(path).map_err(fail)?;
        Self::from_bytes(&bytes, path, expected).map_err(fail)
    }

    fn from_bytes(bytes: &[u8], path: &Path, expected: &Expectations) -> Result<Self, Problem> {
        let proto = decode(bytes)?;
        let meta = PolicyMetadata::from_props(
            proto
                .metadata_props
                .iter()
                .map(|e| (e.key.as_str(), e.value.as_str())),
        )?;
        meta.check(expected)?;
        let graph = proto.graph.as_ref().ok_or_else(no_graph)?;
        check_io(graph)?;
        check_weights(graph)?;

        let tract_err = |e: anyhow::Error| Problem::Tract(format!("{e:#}"));
        let onnx = tract_onnx::onnx();
        let plan: Plan = onnx
            .model_for_proto_model(&proto)
            .and_then(|m| m.with_input_fact(0, f32::fact([1, INPUT_WIDTH]).into()))
            .and_then(|m| m.into_optimized())
            .and_then(|m| {
                check_output_fact(&m, Some(1))?;
                m.into_runnable()
            })
            .map_err(tract_err)?;
        let batch_plan: Plan = onnx
            .model_for_proto_model(&proto)
            .and_then(|m| m.into_optimized())
            .and_then(|m| {
                check_output_fact(&m, None)?;
                m.into_runnable()
            })
            .map_err(tract_err)?;
        let state = TypedSimpleState::new(&plan).map_err(tract_err)?;
        let mut policy = Self {
            path: path.to_path_buf(),
            meta,
            state,
            input: Arc::new(Tensor::zero::<f32>(&[1, INPUT_WIDTH]).map_err(tract_err)?),
            batch_plan,
        };
        // One run now: a graph that cannot produce a finite action level at rest fails here, not in
        // flight, and the first real tick does not pay for first-use work.
        let mut row = [0.0f32; INPUT_WIDTH];
        let mut level_at_origin = [0.0f32; SHARED_OBS];
        level_at_origin[3] = 1.0; // R~ = first two columns of the identity
        level_at_origin[7] = 1.0;
        pack_input(TaskKind::Stabilize.index(), &level_at_origin, &mut row);
        policy
            .act(&row)
            .map_err(|e| Problem::Tract(format!("trial run on a zero observation: {e:#}")))?;
        Ok(policy)
    }

    /// What the file says about itself.
    pub fn metadata(&self) -> &PolicyMetadata {
        &self.meta
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The action for one policy input row (see [`super::network::pack_input`]). Errors (never
    /// panics) on a non-finite input or output, or if tract fails.
    pub fn act(&mut self, row: &[f32; INPUT_WIDTH]) -> crate::Result<[f32; ACTION_DIM]> {
        if let Some(i) = row.iter().position(|x| !x.is_finite()) {
            anyhow::bail!("policy input element {i} is {}", row[i]);
        }
        // Exclusive again after the previous run: tract drops its handles when a turn ends.
        let input = Arc::get_mut(&mut self.input)
            .ok_or_else(|| anyhow::anyhow!("policy input tensor is still shared with tract"))?;
        input
            .try_as_plain_ram_mut()?
            .as_slice_mut::<f32>()?
            .copy_from_slice(row);
        let outputs = self
            .state
            .run(tvec!(TValue::from_const(Arc::clone(&self.input))))?;
        let view = outputs[0].try_as_plain_ram()?;
        let out = view.as_slice::<f32>()?;
        anyhow::ensure!(
            out.len() == ACTION_DIM,
            "policy produced {} values, expected {ACTION_DIM}",
            out.len()
        );
        let a = [out[0], out[1], out[2], out[3]];
        if let Some(i) = a.iter().position(|x| !x.is_finite()) {
            anyhow::bail!("policy output element {i} is {}", a[i]);
        }
        Ok(a)
    }

    /// Actions for many rows at once (evaluation; allocates). `out` is cleared and refilled.
    pub fn act_batch(
        &self,
        rows: &[[f32; INPUT_WIDTH]],
        out: &mut Vec<[f32; ACTION_DIM]>,
    ) -> crate::Result<()> {
        out.clear();
        if rows.is_empty() {
            return Ok(());
        }
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
            anyhow::bail!(
                "policy input row {} element {} is {}",
                i / INPUT_WIDTH,
                i % INPUT_WIDTH,
                flat[i]
            );
        }
        let input = Tensor::from_shape(&[rows.len(), INPUT_WIDTH], &flat)?;
        let outputs = self.batch_plan.run(tvec!(input.into()))?;
        let view = outputs[0].try_as_plain_ram()?;
        let y = view.as_slice::<f32>()?;
        anyhow::ensure!(
            y.len() == rows.len() * ACTION_DIM,
            "policy produced {} values for {} rows",
            y.len(),
            rows.len()
        );
        out.extend(y.chunks_exact(ACTION_DIM).map(|c| [c[0], c[1], c[2], c[3]]));
        Ok(())
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>, Problem> {
    let md = std::fs::metadata(path).map_err(Problem::Io)?;
    if !md.is_file() {
        return Err(Problem::NotAFile);
    }
    std::fs::read(path).map_err(Problem::Io)
}

fn no_graph() -> Problem {
    Problem::NotOnnx("the model holds no graph".into())
}

/// Bytes to a `ModelProto` that at least looks like an ONNX model. Protobuf decoding accepts
/// many byte strings, so a decoded message must also carry an IR version, the default-domain
/// operator set and a graph before it is treated as ONNX.
fn decode(bytes: &[u8]) -> Result<pb::ModelProto, Problem> {
    use prost::Message;
    if bytes.is_empty() {
        return Err(Problem::NotOnnx("the file is empty".into()));
    }
    let proto = pb::ModelProto::decode(bytes)
        .map_err(|e| Problem::NotOnnx(format!("not a protobuf ModelProto ({e})")))?;
    if proto.ir_version <= 0 {
        return Err(Problem::NotOnnx("no IR version".into()));
    }
    if !proto
        .opset_import
        .iter()
        .any(|o| (o.domain.is_empty() || o.domain == "ai.onnx") && o.version > 0)
    {
        return Err(Problem::NotOnnx(
            "no operator set of the default domain is imported".into(),
        ));
    }
    if proto.graph.is_none() {
        return Err(no_graph());
    }
    Ok(proto)
}

/// The graph must declare exactly `obs` float `[batch, 46]` in and `action` float `[batch, 4]`
/// out, with the batch symbolic or 1.
fn check_io(graph: &pb::GraphProto) -> Result<(), Problem> {
    let initializers: std::collections::HashSet<&str> =
        graph.initializer.iter().map(|t| t.name.as_str()).collect();
    // Older exporters list initializers among the inputs; those are not runtime inputs.
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !initializers.contains(i.name.as_str()))
        .collect();
    let one = |what: &str, list: &[&pb::ValueInfoProto], name: &str, width: usize| {
        let names: Vec<&str> = list.iter().map(|v| v.name.as_str()).collect();
        if list.len() != 1 || list[0].name != name {
            return Err(Problem::Graph(format!(
                "{what}s are {names:?}; expected exactly one, named {name:?}"
            )));
        }
        let shape = tensor_shape(list[0]).ok_or_else(|| {
            Problem::Graph(format!(
                "{what} {name:?} is not a float tensor of known rank"
            ))
        })?;
        use pb::tensor_shape_proto::dimension::Value;
        let ok = shape.len() == 2
            && matches!(
                shape[0],
                None | Some(Value::DimParam(_)) | Some(Value::DimValue(1))
            )
            && shape[1] == Some(Value::DimValue(width as i64));
        if !ok {
            return Err(Problem::Graph(format!(
                "{what} {name:?} has shape {}; expected [batch, {width}]",
                shape_str(&shape)
            )));
        }
        Ok(())
    };
    one("input", &inputs, INPUT_NAME, INPUT_WIDTH)?;
    let outputs: Vec<&pb::ValueInfoProto> = graph.output.iter().collect();
    one("output", &outputs, OUTPUT_NAME, ACTION_DIM)
}

type Dims = Vec<Option<pb::tensor_shape_proto::dimension::Value>>;

/// The dimensions of a float tensor's declared shape; `None` when it is not a float tensor
/// with a shape.
fn tensor_shape(v: &pb::ValueInfoProto) -> Option<Dims> {
    match v.r#type.as_ref()?.value.as_ref()? {
        pb::type_proto::Value::TensorType(t)
            if t.elem_type == pb::tensor_proto::DataType::Float as i32 =>
        {
            Some(
                t.shape
                    .as_ref()?
                    .dim
                    .iter()
                    .map(|d| d.value.clone())
                    .collect(),
            )
        }
        _ => None,
    }
}

fn shape_str(dims: &Dims) -> String {
    use pb::tensor_shape_proto::dimension::Value;
    let d: Vec<String> = dims
        .iter()
        .map(|d| match d {
            Some(Value::DimValue(v)) => v.to_string(),
            Some(Value::DimParam(p)) => p.clone(),
            None => "?".into(),
        })
        .collect();
    format!("[{}]", d.join(", "))
}

/// Every float initializer and constant must be finite: a NaN weight turns every action NaN.
fn check_weights(graph: &pb::GraphProto) -> Result<(), Problem> {
    let constants = graph
        .node
        .iter()
        .flat_map(|n| n.attribute.iter())
        .filter_map(|a| a.t.as_ref());
    for t in graph.initializer.iter().chain(constants) {
        if t.data_type != pb::tensor_proto::DataType::Float as i32 {
            continue;
        }
        if !t.external_data.is_empty() || t.data_location == Some(1) {
            return Err(Problem::Graph(format!(
                "tensor `{}` keeps its data outside the file; a policy file must be \
                 self-contained",
                t.name
            )));
        }
        let raw = t
            .raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        let values = t.float_data.iter().copied().chain(raw);
        for (index, value) in values.enumerate() {
            if !value.is_finite() {
                return Err(Problem::NonFinite {
                    name: t.name.clone(),
                    index,
                    value,
                });
            }
        }
    }
    Ok(())
}

/// The optimised model must have one f32 output `[batch, 4]` (`batch` = 1 for the tick plan).
fn check_output_fact(m: &TypedModel, batch: Option<usize>) -> TractResult<()> {
    anyhow::ensure!(
        m.inputs.len() == 1 && m.outputs.len() == 1,
        "the model has {} inputs and {} outputs; expected one of each",
        m.inputs.len(),
        m.outputs.len()
    );
    let fact = m.output_fact(0)?;
    let shape = fact.shape.to_tvec();
    let ok = fact.datum_type == f32::datum_type()
        && shape.len() == 2
        && shape[1] == ACTION_DIM.to_dim()
        && batch.is_none_or(|b| shape[0] == b.to_dim());
    anyhow::ensure!(
        ok,
        "tract infers the output as {fact:?}; expected f32 [batch, {ACTION_DIM}]"
    );
    Ok(())
}
