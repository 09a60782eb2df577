//! Lossless checkpoints: everything a resumed run needs to continue bit for bit — parameters,
//! Adam moments and step, observation and reward normaliser state, the generator state, plus
//! free-form metadata of the training loop.
//!
//! File format (little-endian), safetensors-like so that it is inspectable with `head`:
//!
//! ```text
//! 8 bytes   magic  b"QPCKPT01"
//! 8 bytes   u64    length H of the JSON header
//! H bytes   JSON   {"format": 1, "arch": "mtrl", "scalars": {...}, "extra": {...},
//!                   "tensors": [{"name": "params", "dtype": "f32", "len": 211925}, ...]}
//! ...       the tensors' raw values, in header order (f32 or f64, little-endian)
//! ```
//!
//! Scalars are stored as the integer bit patterns of their floats, so nothing passes through
//! a decimal rendering. Loading checks magic, format, architecture, every tensor's length
//! against the architecture's layout and the total size, and names what does not match.

use super::adam::Adam;
use super::net::{ActorCritic, Arch, Layout};
use super::normalize::{ObsNormalizer, RewardScaler, RunningMeanStd};
use crate::policy::network::{Normalizer, N_TASKS};
use anyhow::{bail, ensure, Context};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

const MAGIC: &[u8; 8] = b"QPCKPT01";
const FORMAT: u32 = 1;
/// A header larger than this is a corrupt file, not a checkpoint.
const MAX_HEADER: u64 = 16 << 20;

/// The whole resumable state of a training run's learner side.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub net: ActorCritic,
    pub adam: Adam,
    pub obs_norm: ObsNormalizer,
    pub reward_scaler: Option<RewardScaler>,
    /// State of the run's generator (`init::Rng::state`).
    pub rng: Option<[u64; 4]>,
    /// The training loop's own metadata (iteration, samples, config, ...).
    pub extra: serde_json::Value,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: u32,
    arch: Arch,
    /// Float scalars as bit patterns (f32 as u32, f64 as u64), integers as they are.
    scalars: BTreeMap<String, u64>,
    extra: serde_json::Value,
    tensors: Vec<TensorInfo>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TensorInfo {
    name: String,
    dtype: String,
    len: u64,
}

enum Data {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Checkpoint {
    /// Write to `path` (through a temporary file and a rename, so a crash mid-write never
    /// leaves a truncated checkpoint under the real name).
    pub fn save(&self, path: &Path) -> crate::Result<()> {
        let bytes = self.to_bytes()?;
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, &bytes)
            .with_context(|| format!("cannot write checkpoint {}", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("cannot move checkpoint into place at {}", path.display()))?;
        Ok(())
    }

    pub fn load(path: &Path) -> crate::Result<Self> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("bad checkpoint {}", path.display()))
    }

    pub fn to_bytes(&self) -> crate::Result<Vec<u8>> {
        let mut scalars = BTreeMap::new();
        let mut tensors: Vec<(String, Data)> = Vec::new();
        let mut f32s = |name: &str, v: &[f32]| tensors.push((name.into(), Data::F32(v.to_vec())));
        f32s("params", &self.net.params);
        f32s("adam.m", &self.adam.m);
        f32s("adam.v", &self.adam.v);
        scalars.insert("adam.beta1".into(), self.adam.beta1.to_bits() as u64);
        scalars.insert("adam.beta2".into(), self.adam.beta2.to_bits() as u64);
        scalars.insert("adam.eps".into(), self.adam.eps.to_bits() as u64);
        scalars.insert("adam.step".into(), self.adam.step);
        let o = &self.obs_norm;
        scalars.insert("obs.enabled".into(), o.enabled as u64);
        scalars.insert("obs.clip".into(), o.clip.to_bits() as u64);
        let mut rms = |name: &str, r: &RunningMeanStd, t: &mut Vec<(String, Data)>| {
            scalars.insert(format!("{name}.count"), r.count.to_bits());
            t.push((format!("{name}.mean"), Data::F64(r.mean.clone())));
            t.push((format!("{name}.var"), Data::F64(r.var.clone())));
        };
        rms("obs.shared", &o.shared, &mut tensors);
        for (k, t) in o.tasks.iter().enumerate() {
            rms(&format!("obs.task{k}"), t, &mut tensors);
        }
        let mut frozen = |name: &str, n: &Normalizer, t: &mut Vec<(String, Data)>| {
            scalars.insert(format!("{name}.clip"), n.clip.to_bits() as u64);
            t.push((format!("{name}.mean"), Data::F32(n.mean.clone())));
            t.push((format!("{name}.inv_std"), Data::F32(n.inv_std.clone())));
        };
        frozen("obs.frozen_shared", &o.frozen_shared, &mut tensors);
        for (k, n) in o.frozen_tasks.iter().enumerate() {
            frozen(&format!("obs.frozen_task{k}"), n, &mut tensors);
        }
        if let Some(r) = &self.reward_scaler {
            scalars.insert("reward.enabled".into(), r.enabled as u64);
            scalars.insert("reward.gamma".into(), r.gamma.to_bits());
            tensors.push(("reward.returns".into(), Data::F64(r.returns.clone())));
            for (k, s) in r.stats.iter().enumerate() {
                scalars.insert(format!("reward.task{k}.count"), s.count.to_bits());
                tensors.push((format!("reward.task{k}.mean"), Data::F64(s.mean.clone())));
                tensors.push((format!("reward.task{k}.var"), Data::F64(s.var.clone())));
            }
        }
        if let Some(s) = &self.rng {
            for (i, w) in s.iter().enumerate() {
                scalars.insert(format!("rng.{i}"), *w);
            }
        }
        let header = Header {
            format: FORMAT,
            arch: self.net.arch,
            scalars,
            extra: self.extra.clone(),
            tensors: tensors
                .iter()
                .map(|(name, d)| TensorInfo {
                    name: name.clone(),
                    dtype: match d {
                        Data::F32(_) => "f32".into(),
                        Data::F64(_) => "f64".into(),
                    },
                    len: match d {
                        Data::F32(v) => v.len() as u64,
                        Data::F64(v) => v.len() as u64,
                    },
                })
                .collect(),
        };
        let json = serde_json::to_vec(&header)?;
        let mut out = Vec::with_capacity(json.len() + 16 + self.net.params.len() * 12);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(json.len() as u64).to_le_bytes());
        out.extend_from_slice(&json);
        for (_, d) in &tensors {
            match d {
                Data::F32(v) => v
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
                Data::F64(v) => v
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            }
        }
        Ok(out)
    }

    pub fn from_bytes(bytes: &[u8]) -> crate::Result<Self> {
        let (header, data) = read_header(bytes)?;
        let mut tensors = read_tensors(&header.tensors, data)?;
        let mut r = Reader {
            scalars: &header.scalars,
            tensors: &mut tensors,
        };
        let layout = Layout::new(header.arch);
        let n = layout.len;
        let net = ActorCritic {
            arch: header.arch,
            layout,
            params: r.f32s("params", Some(n))?,
        };
        let adam = r.adam(n)?;
        let obs_norm = r.obs_normalizer()?;
        let reward_scaler = r.reward_scaler()?;
        let rng = r.rng()?;
        if let Some(name) = r.tensors.keys().next() {
            bail!("unexpected tensor {name:?} in the checkpoint");
        }
        Ok(Self {
            net,
            adam,
            obs_norm,
            reward_scaler,
            rng,
            extra: header.extra,
        })
    }
}

/// The magic bytes, the header's length and the header; returns the header and the bytes
/// after it (the tensors).
fn read_header(bytes: &[u8]) -> crate::Result<(Header, &[u8])> {
    let framed = bytes
        .split_first_chunk::<8>()
        .filter(|(magic, _)| *magic == MAGIC)
        .and_then(|(_, rest)| rest.split_first_chunk::<8>());
    let Some((hlen, rest)) = framed else {
        bail!("not a quadpilot checkpoint (expected the magic bytes \"QPCKPT01\")")
    };
    let hlen = u64::from_le_bytes(*hlen);
    let header_and_data = usize::try_from(hlen)
        .ok()
        .filter(|_| hlen <= MAX_HEADER)
        .and_then(|h| rest.split_at_checked(h));
    let Some((json, data)) = header_and_data else {
        bail!(
            "header length {hlen} does not fit the file of {} bytes",
            bytes.len()
        )
    };
    let header: Header = serde_json::from_slice(json)
        .context("checkpoint header is not valid JSON of the expected shape")?;
    ensure!(
        header.format == FORMAT,
        "checkpoint format {} is not supported (this build reads format {FORMAT})",
        header.format
    );
    Ok((header, data))
}

/// The tensors the header lists, in its order, out of `data`, which they must fill exactly.
fn read_tensors(infos: &[TensorInfo], data: &[u8]) -> crate::Result<BTreeMap<String, Data>> {
    let mut tensors = BTreeMap::new();
    let mut rest = data;
    for t in infos {
        let (tensor, after) = read_tensor(t, rest)?;
        tensors.insert(t.name.clone(), tensor);
        rest = after;
    }
    ensure!(
        rest.is_empty(),
        "{} bytes after the last tensor",
        rest.len()
    );
    Ok(tensors)
}

/// One tensor from the front of `bytes`; returns it and the bytes after it.
fn read_tensor<'a>(t: &TensorInfo, bytes: &'a [u8]) -> crate::Result<(Data, &'a [u8])> {
    let width = match t.dtype.as_str() {
        "f32" => 4,
        "f64" => 8,
        other => bail!(
            "tensor {:?}: unknown dtype {other:?}; allowed: f32, f64",
            t.name
        ),
    };
    let Some(size) = usize::try_from(t.len)
        .ok()
        .and_then(|n| n.checked_mul(width))
    else {
        bail!("tensor {:?}: length {} is too large", t.name, t.len)
    };
    let (raw, rest) = bytes
        .split_at_checked(size)
        .with_context(|| format!("tensor {:?} runs past the end of the file", t.name))?;
    let data = if width == 4 {
        Data::F32(
            raw.as_chunks::<4>()
                .0
                .iter()
                .map(|c| f32::from_le_bytes(*c))
                .collect(),
        )
    } else {
        Data::F64(
            raw.as_chunks::<8>()
                .0
                .iter()
                .map(|c| f64::from_le_bytes(*c))
                .collect(),
        )
    };
    Ok((data, rest))
}

/// Takes named values out of a parsed checkpoint, naming whatever is missing or mis-sized.
struct Reader<'a> {
    scalars: &'a BTreeMap<String, u64>,
    tensors: &'a mut BTreeMap<String, Data>,
}

impl Reader<'_> {
    fn scalar(&self, name: &str) -> crate::Result<u64> {
        self.scalars
            .get(name)
            .copied()
            .with_context(|| format!("missing value {name:?}"))
    }

    fn f32s(&mut self, name: &str, len: Option<usize>) -> crate::Result<Vec<f32>> {
        match self.tensors.remove(name) {
            Some(Data::F32(v)) => check_len(name, v, len),
            Some(Data::F64(_)) => bail!("tensor {name:?} must be f32"),
            None => bail!("missing tensor {name:?}"),
        }
    }

    fn f64s(&mut self, name: &str, len: Option<usize>) -> crate::Result<Vec<f64>> {
        match self.tensors.remove(name) {
            Some(Data::F64(v)) => check_len(name, v, len),
            Some(Data::F32(_)) => bail!("tensor {name:?} must be f64"),
            None => bail!("missing tensor {name:?}"),
        }
    }
}

impl Reader<'_> {
    fn adam(&mut self, n: usize) -> crate::Result<Adam> {
        Ok(Adam {
            beta1: f32::from_bits(self.scalar("adam.beta1")? as u32),
            beta2: f32::from_bits(self.scalar("adam.beta2")? as u32),
            eps: f32::from_bits(self.scalar("adam.eps")? as u32),
            m: self.f32s("adam.m", Some(n))?,
            v: self.f32s("adam.v", Some(n))?,
            step: self.scalar("adam.step")?,
        })
    }

    /// The running statistics `name.{count,mean,var}` of `len` values.
    fn running_mean_std(&mut self, name: &str, len: usize) -> crate::Result<RunningMeanStd> {
        Ok(RunningMeanStd {
            count: f64::from_bits(self.scalar(&format!("{name}.count"))?),
            mean: self.f64s(&format!("{name}.mean"), Some(len))?,
            var: self.f64s(&format!("{name}.var"), Some(len))?,
        })
    }

    /// The frozen normaliser `name.{clip,mean,inv_std}` of `len` values.
    fn frozen_normalizer(&mut self, name: &str, len: usize) -> crate::Result<Normalizer> {
        Ok(Normalizer {
            clip: f32::from_bits(self.scalar(&format!("{name}.clip"))? as u32),
            mean: self.f32s(&format!("{name}.mean"), Some(len))?,
            inv_std: self.f32s(&format!("{name}.inv_std"), Some(len))?,
        })
    }

    /// The observation normaliser: running statistics and frozen normalisers, shared and per
    /// task, each as wide as this build's observation layout.
    fn obs_normalizer(&mut self) -> crate::Result<ObsNormalizer> {
        let fresh = ObsNormalizer::new(true, 1.0);
        let shared = self.running_mean_std("obs.shared", fresh.shared.len())?;
        let mut tasks = Vec::new();
        for (k, t) in fresh.tasks.iter().enumerate().take(N_TASKS) {
            tasks.push(self.running_mean_std(&format!("obs.task{k}"), t.len())?);
        }
        let frozen_shared = self.frozen_normalizer("obs.frozen_shared", fresh.shared.len())?;
        let mut frozen_tasks = Vec::new();
        for (k, t) in fresh.tasks.iter().enumerate().take(N_TASKS) {
            frozen_tasks.push(self.frozen_normalizer(&format!("obs.frozen_task{k}"), t.len())?);
        }
        Ok(ObsNormalizer {
            enabled: self.scalar("obs.enabled")? != 0,
            clip: f32::from_bits(self.scalar("obs.clip")? as u32),
            shared,
            tasks,
            frozen_shared,
            frozen_tasks,
        })
    }

    /// The reward scaler, when the checkpoint has one.
    fn reward_scaler(&mut self) -> crate::Result<Option<RewardScaler>> {
        if !self.scalars.contains_key("reward.enabled") {
            return Ok(None);
        }
        let mut stats = Vec::new();
        for k in 0..N_TASKS {
            stats.push(self.running_mean_std(&format!("reward.task{k}"), 1)?);
        }
        Ok(Some(RewardScaler {
            enabled: self.scalar("reward.enabled")? != 0,
            gamma: f64::from_bits(self.scalar("reward.gamma")?),
            returns: self.f64s("reward.returns", None)?,
            stats,
            per_task: true,
        }))
    }

    /// The run generator's state, when the checkpoint has one.
    fn rng(&self) -> crate::Result<Option<[u64; 4]>> {
        if !self.scalars.contains_key("rng.0") {
            return Ok(None);
        }
        Ok(Some([
            self.scalar("rng.0")?,
            self.scalar("rng.1")?,
            self.scalar("rng.2")?,
            self.scalar("rng.3")?,
        ]))
    }
}

fn check_len<T>(name: &str, v: Vec<T>, len: Option<usize>) -> crate::Result<Vec<T>> {
    if let Some(n) = len {
        ensure!(
            v.len() == n,
            "tensor {name:?} has {} values; this architecture needs {n}",
            v.len()
        );
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Checkpoint {
        let mut net = ActorCritic::new(Arch::Separate, -0.5, 3);
        net.params[7] = f32::from_bits(0x0000_0001); // a subnormal survives exactly
        let mut adam = Adam::new(net.params.len(), 0.9, 0.999, 1e-5);
        adam.m[3] = 1.25e-7;
        adam.v[5] = 3.5e-9;
        adam.step = 17;
        let mut obs_norm = ObsNormalizer::new(true, 10.0);
        obs_norm.shared.mean[2] = 0.1 + 0.2; // not a short decimal
        obs_norm.tasks[1].var[3] = 7.0;
        obs_norm.freeze();
        let mut rs = RewardScaler::new(true, 0.99, 4);
        rs.scale(2, 1, 0.37, false);
        Checkpoint {
            net,
            adam,
            obs_norm,
            reward_scaler: Some(rs),
            rng: Some([1, 2, 3, u64::MAX]),
            extra: serde_json::json!({"iteration": 12, "samples": 393216}),
        }
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let c = sample();
        let back = Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap();
        assert_eq!(back, c);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.net.params), bits(&c.net.params));
        assert_eq!(
            back.obs_norm.shared.mean[2].to_bits(),
            (0.1f64 + 0.2).to_bits()
        );
    }

    #[test]
    fn damaged_files_are_rejected_with_a_reason() {
        let bytes = sample().to_bytes().unwrap();
        let e = Checkpoint::from_bytes(&bytes[..bytes.len() - 4]).unwrap_err();
        assert!(format!("{e:#}").contains("past the end"), "{e:#}");
        let e = Checkpoint::from_bytes(b"PK\x03\x04 not a checkpoint").unwrap_err();
        assert!(format!("{e:#}").contains("magic"), "{e:#}");
        let mut extra = bytes.clone();
        extra.extend_from_slice(&[0; 8]);
        let e = Checkpoint::from_bytes(&extra).unwrap_err();
        assert!(format!("{e:#}").contains("after the last tensor"), "{e:#}");
    }

    #[test]
    fn wrong_architecture_size_is_named() {
        let mut c = sample();
        c.net.params.pop();
        c.adam.m.pop();
        c.adam.v.pop();
        let e = Checkpoint::from_bytes(&c.to_bytes().unwrap()).unwrap_err();
        assert!(format!("{e:#}").contains("\"params\""), "{e:#}");
    }
}
