//! Reading a policy file's actor back: the [`ActorNetwork`] a quadpilot-written ONNX file holds,
//! recovered from the initializers [`super::export`] names (`norm.shared.mean`,
//! `shared_encoder.0.weight`, `task_encoder.racing.1.bias`, ...), so `quadpilot train
//! --init-policy` can start from a shipped policy. The file is first loaded by the production
//! loader (every check `fly` makes, and a trial run in tract); a file this build did not write
//! fails here with the name it missed.

use super::export;
use super::metadata::PolicyMetadata;
use super::network::{Activation, ActorArch, ActorNetwork, Dense, Mlp, Normalizer, N_TASKS};
use super::{Expectations, OnnxPolicy, PolicyFileError, Problem};
use crate::tasks::TaskKind;
use std::collections::HashMap;
use std::path::Path;
use tract_onnx::pb;

/// The actor and metadata of the quadpilot policy file at `path`, checked as `fly` checks it
/// against `expected`; the network is verified to compute what the file computes.
pub fn read_actor_network(
    path: &Path,
    expected: &Expectations,
) -> Result<(ActorNetwork, PolicyMetadata), PolicyFileError> {
    let policy = OnnxPolicy::load(path, expected)?;
    let fail = |what: String| PolicyFileError {
        path: path.to_path_buf(),
        problem: Problem::NotOnnx(what),
    };
    let bytes = std::fs::read(path).map_err(|e| fail(format!("reading it again: {e}")))?;
    let proto = {
        use prost::Message;
        pb::ModelProto::decode(bytes.as_slice()).map_err(|e| fail(format!("{e}")))?
    };
    let meta = policy.metadata().clone();
    let net = actor_network(&proto, &meta.provenance.architecture).map_err(|e| {
        fail(format!(
            "its actor cannot be read back (not written by this build's exporter?): {e}"
        ))
    })?;
    // The recovered network must be the file: written again, it is the same graph.
    let again = export::model_proto(&net, &meta).map_err(|e| fail(format!("{e:#}")))?;
    if again.graph != proto.graph {
        return Err(fail(
            "its graph differs from the one this build writes for the recovered actor".into(),
        ));
    }
    Ok((net, meta))
}

/// The float initializers of a graph by name.
struct Weights<'a> {
    by_name: HashMap<&'a str, &'a pb::TensorProto>,
    tanh: std::collections::HashSet<&'a str>,
}

impl<'a> Weights<'a> {
    fn new(g: &'a pb::GraphProto) -> Self {
        Self {
            by_name: g.initializer.iter().map(|t| (t.name.as_str(), t)).collect(),
            tanh: g
                .node
                .iter()
                .filter(|n| n.op_type == "Tanh")
                .map(|n| n.name.as_str())
                .collect(),
        }
    }

    fn floats(&self, name: &str) -> Result<(Vec<f32>, Vec<usize>), String> {
        let t = self
            .by_name
            .get(name)
            .ok_or_else(|| format!("no initializer {name:?}"))?;
        let dims: Vec<usize> = t.dims.iter().map(|&d| d.max(0) as usize).collect();
        let data: Vec<f32> = if !t.raw_data.is_empty() {
            t.raw_data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        } else {
            t.float_data.clone()
        };
        let want: usize = dims.iter().product();
        if data.len() != want {
            return Err(format!(
                "{name:?} holds {} values for dims {dims:?}",
                data.len()
            ));
        }
        Ok((data, dims))
    }

    fn normalizer(&self, name: &str) -> Result<Normalizer, String> {
        let (mean, _) = self.floats(&format!("{name}.mean"))?;
        let (inv_std, _) = self.floats(&format!("{name}.inv_std"))?;
        let (clip, _) = self.floats(&format!("{name}.clip_max"))?;
        Ok(Normalizer {
            mean,
            inv_std,
            clip: *clip
                .first()
                .ok_or_else(|| format!("{name}.clip_max is empty"))?,
        })
    }

    fn mlp(&self, name: &str) -> Result<Mlp, String> {
        let mut layers = Vec::new();
        while self
            .by_name
            .contains_key(format!("{name}.{}.weight", layers.len()).as_str())
        {
            let i = layers.len();
            let (weight, dims) = self.floats(&format!("{name}.{i}.weight"))?;
            let (bias, _) = self.floats(&format!("{name}.{i}.bias"))?;
            let [outputs, inputs] = dims[..] else {
                return Err(format!("{name}.{i}.weight has dims {dims:?}"));
            };
            let activation = if self.tanh.contains(format!("{name}.{i}").as_str()) {
                Activation::Tanh
            } else {
                Activation::Identity
            };
            layers.push(Dense {
                inputs,
                outputs,
                weight,
                bias,
                activation,
            });
        }
        if layers.is_empty() {
            return Err(format!("no layers of {name:?}"));
        }
        Ok(Mlp { layers })
    }
}

/// The actor of architecture `arch` in `proto`'s graph.
fn actor_network(proto: &pb::ModelProto, arch: &str) -> Result<ActorNetwork, String> {
    let g = proto.graph.as_ref().ok_or("no graph")?;
    let w = Weights::new(g);
    let tasks = TaskKind::LEARNED.to_vec();
    let per_task = |part: &str| -> Result<Vec<Mlp>, String> {
        tasks
            .iter()
            .map(|t| w.mlp(&format!("{part}.{t}")))
            .collect()
    };
    let arch = match arch {
        "mtrl" => ActorArch::Mtrl {
            shared: w.mlp("shared_encoder")?,
            task: per_task("task_encoder")?,
            actor: w.mlp("actor")?,
        },
        "separate" => ActorArch::Separate {
            shared: w.mlp("shared_encoder")?,
            task: per_task("task_encoder")?,
            actor: w.mlp("actor")?,
        },
        "actor" => ActorArch::Actor {
            encoders: per_task("encoder")?,
            actor: w.mlp("actor")?,
        },
        "single" => ActorArch::Single {
            actors: per_task("actor")?,
        },
        other => return Err(format!("architecture {other:?}")),
    };
    debug_assert_eq!(tasks.len(), N_TASKS);
    Ok(ActorNetwork {
        arch,
        tasks: tasks.clone(),
        shared_norm: w.normalizer("norm.shared")?,
        task_norm: tasks
            .iter()
            .map(|t| w.normalizer(&format!("norm.{t}")))
            .collect::<Result<_, _>>()?,
    })
}
