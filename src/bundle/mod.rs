//! A model bundle: what `nesypr train` produces and the runtime loads. A folder with
//! `manifest.toml` (the base GGUF and its sha256, the architecture, the memory layers and
//! sizes — for the memory-less baseline `kind = "adapter"` and its rank —, the
//! prompt-format version, the training data and settings, the metrics measured) and
//! `memory.safetensors` (the memory modules and the procedure-book, or the adapter, f16,
//! memory-mapped at load). Its fingerprint, a sha256 over the base model's hash, the
//! prompt format and the memory file, is what procedure banks are tied to.
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::memory::{MemoryConfig, MemoryError, MemoryWeights};

pub const MANIFEST: &str = "manifest.toml";
pub const MEMORY: &str = "memory.safetensors";
/// Version of the bundle layout (2: memory weights stored as f16).
pub const BUNDLE_FORMAT: u32 = 2;

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a valid manifest: {msg}")]
    Manifest { path: PathBuf, msg: String },
    /// A bundle is trained, not shipped whole: a folder without a manifest says how to make it.
    #[error(
        "{dir}: no trained bundle there; train it first: nesypr train --config {config} \
         (docs/memory.md)"
    )]
    Untrained { dir: PathBuf, config: PathBuf },
    #[error(
        "{bundle}: the base model {gguf} has sha256 {found}, but the bundle was trained on \
         {expected}; use the GGUF it names (tools/setup fetches the default one)"
    )]
    BaseMismatch {
        bundle: PathBuf,
        gguf: PathBuf,
        expected: String,
        found: String,
    },
    #[error("{path}: bundle format {found}, this build reads {BUNDLE_FORMAT}")]
    Format { path: PathBuf, found: u32 },
    #[error(
        "{path}: trained with prompt format {found}, this build writes prompts in format \
         {expected}; retrain the bundle (`nesypr train`)"
    )]
    PromptFormat {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error(transparent)]
    Memory(#[from] MemoryError),
}

/// The base model a bundle extends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Base {
    /// The GGUF, relative to the asset folder (or absolute).
    pub file: String,
    pub sha256: String,
    pub architecture: String,
    pub blocks: usize,
    pub hidden: usize,
}

/// How the bundle was trained, as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Training {
    /// The training config, as given.
    pub config: String,
    /// Train problems used, per domain file.
    pub problems: BTreeMap<String, Vec<String>>,
    /// Train problems without a plan (left out).
    pub unsolved: Vec<String>,
    /// Of the problems used, how many the teacher labelled with an optimal plan (the rest
    /// with the satisficing search's).
    #[serde(default)]
    pub optimal_labels: usize,
    pub examples: usize,
    /// Tokens over all examples (prefix, task and plan).
    #[serde(default)]
    pub tokens: usize,
    pub steps: usize,
    pub seed: u64,
    pub wall_s: f64,
    /// Of `wall_s`: the base model's pass over the examples, and the optimization steps.
    pub features_s: f64,
    pub steps_s: f64,
    pub machine: String,
    /// Mean cross-entropy over the plan tokens, and the VQ loss, of the last epoch.
    pub final_ce: f64,
    pub final_vq: f64,
    /// Distinct procedure-units chosen over the training set, and the perplexity of their
    /// usage (exp of the entropy).
    pub units_used: usize,
    pub unit_perplexity: f64,
    /// Mean cross-entropy over the held-out validation problems (the config's `val`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_ce: Option<f64>,
}

/// The manifest of a bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub name: String,
    pub prompt_format: u32,
    pub fingerprint: String,
    pub base: Base,
    pub memory: MemoryConfig,
    pub training: Training,
    /// Metric name → value, as `nesypr score` measured them (e.g. `minecraft_test.csr`).
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
}

/// A loaded bundle: the manifest and the mapped memory weights.
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub weights: MemoryWeights,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BundleError + '_ {
    move |source| BundleError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The sha256 of a file, hex.
pub fn sha256_file(path: &Path) -> Result<String, BundleError> {
    let mut f = std::fs::File::open(path).map_err(io(path))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(io(path))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The fingerprint of a bundle: sha256 of the base's sha256, the prompt format and the
/// memory file's sha256.
pub fn fingerprint(base_sha: &str, prompt_format: u32, memory_sha: &str) -> String {
    let mut h = Sha256::new();
    h.update(b"nesypr-bundle-v1\n");
    h.update(base_sha.as_bytes());
    h.update(format!("\nprompt {prompt_format}\n").as_bytes());
    h.update(memory_sha.as_bytes());
    hex(&h.finalize())
}

/// Where a manifest's base GGUF is: absolute as written, else under the asset folder.
pub fn base_path(file: &str) -> PathBuf {
    let p = PathBuf::from(file);
    if p.is_absolute() {
        p
    } else {
        crate::assets::dir().join(p)
    }
}

impl Manifest {
    pub fn read(dir: &Path) -> Result<Self, BundleError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => BundleError::Untrained {
                dir: dir.to_path_buf(),
                config: dir.with_extension("toml"),
            },
            _ => io(&path)(e),
        })?;
        let m: Manifest = toml::from_str(&text).map_err(|e| BundleError::Manifest {
            path: path.clone(),
            msg: e.to_string(),
        })?;
        if m.format != BUNDLE_FORMAT {
            return Err(BundleError::Format {
                path,
                found: m.format,
            });
        }
        if m.prompt_format != crate::prompt::FORMAT_VERSION {
            return Err(BundleError::PromptFormat {
                path,
                found: m.prompt_format,
                expected: crate::prompt::FORMAT_VERSION,
            });
        }
        Ok(m)
    }

    pub fn write(&self, dir: &Path) -> Result<(), BundleError> {
        let path = dir.join(MANIFEST);
        let text = toml::to_string(self).map_err(|e| BundleError::Manifest {
            path: path.clone(),
            msg: e.to_string(),
        })?;
        std::fs::write(&path, text).map_err(io(&path))
    }
}

/// Writes a bundle folder: the memory file, then the manifest with its fingerprint.
pub fn save(
    dir: &Path,
    mut manifest: Manifest,
    weights: &MemoryWeights,
) -> Result<Manifest, BundleError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mem = dir.join(MEMORY);
    weights.save(&mem)?;
    manifest.memory = weights.config().clone();
    manifest.fingerprint = fingerprint(
        &manifest.base.sha256,
        manifest.prompt_format,
        &sha256_file(&mem)?,
    );
    manifest.write(dir)?;
    Ok(manifest)
}

impl Bundle {
    /// Opens a bundle, checking that `gguf` (default: the manifest's base) is the file it
    /// was trained on and that the memory file matches the fingerprint.
    pub fn open(dir: &Path, gguf: Option<&Path>) -> Result<(Self, PathBuf), BundleError> {
        let manifest = Manifest::read(dir)?;
        let gguf = gguf.map_or_else(|| base_path(&manifest.base.file), Path::to_path_buf);
        let found = sha256_file(&gguf)?;
        if found != manifest.base.sha256 {
            return Err(BundleError::BaseMismatch {
                bundle: dir.to_path_buf(),
                gguf,
                expected: manifest.base.sha256.clone(),
                found,
            });
        }
        let mem = dir.join(MEMORY);
        let fp = fingerprint(&found, manifest.prompt_format, &sha256_file(&mem)?);
        if fp != manifest.fingerprint {
            return Err(BundleError::Manifest {
                path: dir.join(MANIFEST),
                msg: format!(
                    "fingerprint {} does not match the files ({fp}): {MEMORY} was changed",
                    manifest.fingerprint
                ),
            });
        }
        let weights = MemoryWeights::open(manifest.memory.clone(), &mem)?;
        Ok((
            Self {
                dir: dir.to_path_buf(),
                manifest,
                weights,
            },
            gguf,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::tests::{tiny_adapter_cfg, tiny_cfg, tiny_gguf};
    use crate::memory::weights::init;

    fn manifest(gguf: &Path) -> Manifest {
        Manifest {
            format: BUNDLE_FORMAT,
            name: "tiny".into(),
            prompt_format: crate::prompt::FORMAT_VERSION,
            fingerprint: String::new(),
            base: Base {
                file: gguf.display().to_string(),
                sha256: sha256_file(gguf).unwrap(),
                architecture: "llama".into(),
                blocks: 3,
                hidden: 32,
            },
            memory: tiny_cfg(),
            training: Training::default(),
            metrics: BTreeMap::from([("x.csr".to_string(), 12.5)]),
        }
    }

    #[test]
    fn save_and_open_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let gguf = dir.path().join("tiny.gguf");
        tiny_gguf(&gguf, 1);
        let w = MemoryWeights::from_tensors(tiny_cfg(), &init(&tiny_cfg(), 3)).unwrap();
        let out = dir.path().join("bundle");
        let saved = save(&out, manifest(&gguf), &w).unwrap();
        assert_eq!(saved.fingerprint.len(), 64);
        let (b, path) = Bundle::open(&out, None).unwrap();
        assert_eq!(path, gguf);
        assert_eq!(b.manifest, saved);
        assert_eq!(b.weights.tensors(), w.tensors());
        // Readable by another user (the daemon's service user), as the manifest is.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = |f: &str| std::fs::metadata(out.join(f)).unwrap().permissions().mode();
            assert_eq!(mode(MEMORY) & 0o777, 0o644);
            assert_eq!(mode(MEMORY) & 0o044, mode(MANIFEST) & 0o044);
        }
    }

    #[test]
    fn an_adapter_bundle_records_its_kind() {
        let dir = tempfile::tempdir().unwrap();
        let gguf = dir.path().join("tiny.gguf");
        tiny_gguf(&gguf, 1);
        let cfg = tiny_adapter_cfg();
        let w = MemoryWeights::from_tensors(cfg.clone(), &init(&cfg, 3)).unwrap();
        let out = dir.path().join("bundle");
        save(&out, manifest(&gguf), &w).unwrap();
        let text = std::fs::read_to_string(out.join(MANIFEST)).unwrap();
        assert!(text.contains("kind = \"adapter\""), "{text}");
        assert!(text.contains("adapter_rank = 12"), "{text}");
        let (b, _) = Bundle::open(&out, None).unwrap();
        assert!(b.manifest.memory.is_adapter());
        assert_eq!(b.weights.tensors(), w.tensors());
        // A memory bundle's manifest does not name a kind (older bundles read unchanged).
        let m = dir.path().join("memory");
        let w = MemoryWeights::from_tensors(tiny_cfg(), &init(&tiny_cfg(), 3)).unwrap();
        save(&m, manifest(&gguf), &w).unwrap();
        let text = std::fs::read_to_string(m.join(MANIFEST)).unwrap();
        assert!(
            !text.contains("kind") && !text.contains("adapter_rank"),
            "{text}"
        );
    }

    #[test]
    fn a_different_base_or_memory_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let gguf = dir.path().join("tiny.gguf");
        tiny_gguf(&gguf, 1);
        let w = MemoryWeights::from_tensors(tiny_cfg(), &init(&tiny_cfg(), 3)).unwrap();
        let out = dir.path().join("bundle");
        save(&out, manifest(&gguf), &w).unwrap();
        // Another GGUF at the manifest's path.
        let other = dir.path().join("other.gguf");
        tiny_gguf(&other, 2);
        let e = Bundle::open(&out, Some(&other)).err().unwrap();
        assert!(matches!(e, BundleError::BaseMismatch { .. }), "{e}");
        assert!(e.to_string().contains("other.gguf"), "{e}");
        // A changed memory file no longer matches the fingerprint.
        let w2 = MemoryWeights::from_tensors(tiny_cfg(), &init(&tiny_cfg(), 4)).unwrap();
        w2.save(&out.join(MEMORY)).unwrap();
        let e = Bundle::open(&out, None).err().unwrap().to_string();
        assert!(e.contains("fingerprint"), "{e}");
    }
}
