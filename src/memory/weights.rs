//! The parameters of a memory module and its procedure-book: seeded initialization (zero
//! output projections, so the extended model starts as the base model), and a safetensors
//! file memory-mapped at load whose f16 data the inference path borrows in place (f16
//! halves the bundle: four SmolLM2 memory layers take 9.2 MB instead of 18.4 MB; training
//! and its checkpoints stay in f32).

use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

use half::f16;
use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors};

use super::{MemoryConfig, MemoryError, NamedTensors};

/// A small deterministic generator (SplitMix64) so that a seed fixes an initialization
/// on every machine.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The generator's state, to resume it with [`Rng::new`].
    pub fn state(&self) -> u64 {
        self.0
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u = self.uniform().max(1e-7);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    }

    /// Uniform index below `n` (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// The initial values of every tensor of `cfg` (in [`MemoryConfig::tensors`] order).
/// Output projections `w_o` and the read gate are zero, so the read adds exactly zero
/// (an adapter's `w_o` too; its `w_d` is random, its bias `b_d` zero).
pub fn init(cfg: &MemoryConfig, seed: u64) -> NamedTensors {
    let mut rng = Rng::new(seed);
    let std_in = 1.0 / (cfg.hidden as f32).sqrt();
    cfg.tensors()
        .into_iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let kind = name.rsplit('.').next().unwrap_or("");
            let scale = match kind {
                "slots" | "book" => 1.0,
                "w_qw" | "w_kw" | "w_vw" | "w_up" | "w_qr" | "w_kr" | "w_d" => std_in,
                _ => 0.0,
            };
            let data = (0..n).map(|_| rng.normal() * scale).collect();
            (name, shape, data)
        })
        .collect()
}

/// One memory layer's parameters, borrowed (matrices row-major, `in × out`).
#[derive(Debug, Clone, Copy)]
pub struct Layer<'a> {
    pub slots: &'a [f16],
    pub w_qw: &'a [f16],
    pub w_kw: &'a [f16],
    pub w_vw: &'a [f16],
    pub w_up: &'a [f16],
    pub b_up: &'a [f16],
    pub w_qr: &'a [f16],
    pub w_kr: &'a [f16],
    pub g_o: &'a [f16],
    pub b_o: &'a [f16],
    pub w_o: &'a [f16],
}

/// One adapter layer's parameters, borrowed: `w_d` (D × r), `b_d` (r), `w_o` (r × D).
#[derive(Debug, Clone, Copy)]
pub struct AdapterLayer<'a> {
    pub w_d: &'a [f16],
    pub b_d: &'a [f16],
    pub w_o: &'a [f16],
}

enum Data {
    /// A safetensors file; the f16 data starts at byte `start`.
    Mapped {
        map: Mmap,
        start: usize,
    },
    Owned(Vec<f16>),
}

/// The memory module's parameters and the procedure-book, mapped from a file or owned.
pub struct MemoryWeights {
    cfg: MemoryConfig,
    data: Data,
    /// Where each tensor of [`MemoryConfig::tensors`] lies in the data, in that order.
    ranges: Vec<Range<usize>>,
}

impl MemoryWeights {
    /// Takes tensors by name (f32, row-major, rounded to f16 here), checking that every
    /// one of `cfg` is there with its shape.
    pub fn from_tensors(
        cfg: MemoryConfig,
        tensors: &[(String, Vec<usize>, Vec<f32>)],
    ) -> Result<Self, MemoryError> {
        let mut data = Vec::new();
        let mut at = HashMap::new();
        for (name, shape, values) in tensors {
            if shape.iter().product::<usize>() != values.len() {
                return Err(MemoryError::Config(format!(
                    "tensor {name}: shape {shape:?} but {} values",
                    values.len()
                )));
            }
            at.insert(
                name.clone(),
                (shape.clone(), data.len()..data.len() + values.len()),
            );
            data.extend(values.iter().map(|&v| f16::from_f32(v)));
        }
        Self::place(cfg, Data::Owned(data), &at, "(in memory)")
    }

    /// Maps a safetensors file written by [`MemoryWeights::save`] (or the trainer).
    pub fn open(cfg: MemoryConfig, path: &Path) -> Result<Self, MemoryError> {
        let file = path.display().to_string();
        let err = |msg: String| MemoryError::Weights {
            file: file.clone(),
            msg,
        };
        let f = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
        // SAFETY: the file is opened read-only; a bundle is not modified while in use.
        let map = unsafe { Mmap::map(&f) }.map_err(|e| err(e.to_string()))?;
        let (header, meta) = SafeTensors::read_metadata(&map).map_err(|e| err(e.to_string()))?;
        let start = 8 + header;
        if !(map.as_ptr() as usize + start).is_multiple_of(2) {
            return Err(err("tensor data is not 2-byte aligned".into()));
        }
        let mut at = HashMap::new();
        for (name, info) in meta.tensors() {
            if info.dtype != Dtype::F16 {
                return Err(err(format!(
                    "tensor {name} is {:?}; memory weights are stored as F16 (retrain or \
                     re-save the bundle with this build)",
                    info.dtype
                )));
            }
            let (a, b) = info.data_offsets;
            if !a.is_multiple_of(2) || !b.is_multiple_of(2) || start + b > map.len() {
                return Err(err(format!("tensor {name} has bad offsets {a}..{b}")));
            }
            at.insert(name, (info.shape.clone(), a / 2..b / 2));
        }
        Self::place(cfg, Data::Mapped { map, start }, &at, &file)
    }

    fn place(
        cfg: MemoryConfig,
        data: Data,
        at: &HashMap<String, (Vec<usize>, Range<usize>)>,
        file: &str,
    ) -> Result<Self, MemoryError> {
        let mut ranges = Vec::new();
        for (name, shape) in cfg.tensors() {
            let Some((have, r)) = at.get(&name) else {
                return Err(MemoryError::Weights {
                    file: file.into(),
                    msg: format!("tensor {name} is missing"),
                });
            };
            if *have != shape {
                return Err(MemoryError::Weights {
                    file: file.into(),
                    msg: format!("tensor {name} has shape {have:?}, the config wants {shape:?}"),
                });
            }
            ranges.push(r.clone());
        }
        Ok(Self { cfg, data, ranges })
    }

    pub fn config(&self) -> &MemoryConfig {
        &self.cfg
    }

    fn floats(&self) -> &[f16] {
        match &self.data {
            Data::Owned(v) => v,
            Data::Mapped { map, start } => {
                let bytes = &map[*start..];
                // SAFETY: alignment was checked at open; every bit pattern is an f16.
                let (pre, floats, _) = unsafe { bytes.align_to::<f16>() };
                debug_assert!(pre.is_empty());
                floats
            }
        }
    }

    /// The tensors of layer `i`, `N` of them a layer, in [`MemoryConfig::tensors`] order.
    fn layer_tensors<const N: usize>(&self, i: usize) -> [&[f16]; N] {
        let f = self.floats();
        std::array::from_fn(|k| &f[self.ranges[i * N + k].clone()])
    }

    /// Memory layer `i` (an index into `config().layers`) of a memory module.
    pub fn layer(&self, i: usize) -> Layer<'_> {
        debug_assert!(!self.cfg.is_adapter());
        let [
            slots,
            w_qw,
            w_kw,
            w_vw,
            w_up,
            b_up,
            w_qr,
            w_kr,
            g_o,
            b_o,
            w_o,
        ] = self.layer_tensors::<11>(i);
        Layer {
            slots,
            w_qw,
            w_kw,
            w_vw,
            w_up,
            b_up,
            w_qr,
            w_kr,
            g_o,
            b_o,
            w_o,
        }
    }

    /// Adapter layer `i` (an index into `config().layers`) of an adapter.
    pub fn adapter(&self, i: usize) -> AdapterLayer<'_> {
        debug_assert!(self.cfg.is_adapter());
        let [w_d, b_d, w_o] = self.layer_tensors::<3>(i);
        AdapterLayer { w_d, b_d, w_o }
    }

    /// The procedure-book C, K × d (empty for an adapter).
    pub fn book(&self) -> &[f16] {
        if self.cfg.is_adapter() {
            return &[];
        }
        self.ranges
            .last()
            .map_or(&[][..], |r| &self.floats()[r.clone()])
    }

    /// The procedure-book widened to f32, for the nearest-unit search and the Gram table
    /// (K × d is small: 32 KB for K = 256, d = 32).
    pub fn book_f32(&self) -> Vec<f32> {
        self.book().iter().map(|v| v.to_f32()).collect()
    }

    /// Every tensor by name with its shape and values as f32 (to save or to compare).
    pub fn tensors(&self) -> NamedTensors {
        let f = self.floats();
        self.cfg
            .tensors()
            .into_iter()
            .zip(&self.ranges)
            .map(|((n, shape), r)| (n, shape, f[r.clone()].iter().map(|v| v.to_f32()).collect()))
            .collect()
    }

    /// Writes every tensor as f16 safetensors, the bundle's memory file.
    pub fn save(&self, path: &Path) -> Result<(), MemoryError> {
        let t: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors()
            .into_iter()
            .map(|(n, s, v)| {
                let bytes = v
                    .iter()
                    .flat_map(|&x| f16::from_f32(x).to_le_bytes())
                    .collect();
                (n, s, bytes)
            })
            .collect();
        write_tensors(Dtype::F16, &t, path)
    }
}

/// Writes named f32 tensors as a safetensors file (training checkpoints).
pub fn save_tensors(
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    path: &Path,
) -> Result<(), MemoryError> {
    let t: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            (
                n.clone(),
                s.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        })
        .collect();
    write_tensors(Dtype::F32, &t, path)
}

/// Writes tensors given as little-endian bytes of `dtype`.
fn write_tensors(
    dtype: Dtype,
    tensors: &[(String, Vec<usize>, Vec<u8>)],
    path: &Path,
) -> Result<(), MemoryError> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, shape, bytes)| {
            safetensors::tensor::TensorView::new(dtype, shape.clone(), bytes)
                .map(|t| (n.clone(), t))
        })
        .collect::<Result<_, _>>()
        .map_err(|e| MemoryError::Weights {
            file: path.display().to_string(),
            msg: e.to_string(),
        })?;
    let err = |msg: String| MemoryError::Weights {
        file: path.display().to_string(),
        msg,
    };
    safetensors::serialize_to_file(views, None, path).map_err(|e| err(e.to_string()))?;
    // safetensors writes through a private temporary file (mode 0600): a bundle trained by
    // one user must stay readable by the daemon's service user, like any file we write.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644))
            .map_err(|e| err(e.to_string()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> MemoryConfig {
        MemoryConfig {
            layers: vec![1, 2],
            hidden: 16,
            slots: 3,
            units: 8,
            unit_dim: 4,
            key_dim: 4,
            kind: crate::memory::Kind::Memory,
            adapter_rank: 0,
        }
    }

    #[test]
    fn save_and_map_round_trip() {
        let t = init(&cfg(), 7);
        let w = MemoryWeights::from_tensors(cfg(), &t).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("memory.safetensors");
        w.save(&path).unwrap();
        let m = MemoryWeights::open(cfg(), &path).unwrap();
        assert_eq!(m.tensors(), w.tensors());
        assert_eq!(m.layer(1).w_vw, w.layer(1).w_vw);
        assert!(m.layer(0).w_o.iter().all(|&v| v == f16::ZERO));
        // Stored as f16: values come back rounded to f16, not more.
        let (_, _, v) = &t[2];
        let back = &w.tensors()[2].2;
        assert!(
            v.iter()
                .zip(back)
                .all(|(a, b)| (a - b).abs() <= 1e-3 * a.abs() + 1e-7)
        );
        // A config that wants other shapes is refused, naming the tensor.
        let mut other = cfg();
        other.slots = 4;
        let e = MemoryWeights::open(other, &path).err().unwrap().to_string();
        assert!(e.contains("mem.0.slots"), "{e}");
    }

    #[test]
    fn init_is_seeded() {
        assert_eq!(init(&cfg(), 1), init(&cfg(), 1));
        assert_ne!(init(&cfg(), 1), init(&cfg(), 2));
    }
}
