//! The training examples' base-model features (`memory::graph::Features`) kept on disk.
//! The backbone's pass over an example costs seconds on a small CPU, and the same prompts
//! come back in every run of a domain (other steps, lr or seeds): each example's features
//! are stored once under a key that fixes everything they depend on, and read back one
//! example per step, so that a training set larger than memory still trains.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::TrainError;
use crate::memory::MemoryConfig;
use crate::memory::graph::{Batch, Features, FrozenTop, TokenExample};

/// Version of the cached file layout; part of the key.
const CACHE_FORMAT: u32 = 1;

/// The examples a trainer steps through: features held in memory or in files of the
/// cache, or tokens whose features the device computes for each batch (a GPU runs the
/// base model over a batch in milliseconds, faster than reading it back).
pub enum Examples {
    InMemory(Vec<Features>),
    OnDisk(Vec<PathBuf>),
    Tokens(Vec<TokenExample>),
}

impl Examples {
    pub fn len(&self) -> usize {
        match self {
            Examples::InMemory(v) => v.len(),
            Examples::OnDisk(v) => v.len(),
            Examples::Tokens(v) => v.len(),
        }
    }

    /// The examples `idx` as one batch on the top's device.
    pub fn batch(
        &self,
        top: &FrozenTop,
        cfg: &MemoryConfig,
        idx: &[usize],
    ) -> Result<Batch, TrainError> {
        let missing = |i: usize| TrainError::Data(format!("no example {i}"));
        if let Examples::Tokens(v) = self {
            let picked = idx
                .iter()
                .map(|&i| v.get(i).cloned().ok_or_else(|| missing(i)))
                .collect::<Result<Vec<_>, _>>()?;
            return Ok(top.extract(cfg, &picked)?);
        }
        let owned = idx
            .iter()
            .map(|&i| self.get(i))
            .collect::<Result<Vec<_>, _>>()?;
        let refs: Vec<&Features> = owned.iter().map(|c| &**c).collect();
        Ok(Batch::from_features(top, &refs)?)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Example `i` (read from its file when on disk).
    pub fn get(&self, i: usize) -> Result<Cow<'_, Features>, TrainError> {
        match self {
            Examples::InMemory(v) => v
                .get(i)
                .map(Cow::Borrowed)
                .ok_or_else(|| TrainError::Data(format!("no example {i}"))),
            Examples::OnDisk(v) => {
                let path = v
                    .get(i)
                    .ok_or_else(|| TrainError::Data(format!("no example {i}")))?;
                read(path).map(Cow::Owned)
            }
            Examples::Tokens(_) => Err(TrainError::Data(
                "token examples have no stored features: use `batch`".into(),
            )),
        }
    }
}

/// The cache file of an example: a sha256 over the base model's sha256, the memory
/// layers, the length of the shared prefix, the tokens and the plan marker's position.
pub fn path(
    dir: &Path,
    base_sha: &str,
    layers: &[usize],
    prefix_len: usize,
    tokens: &[u32],
    plan_start: usize,
) -> PathBuf {
    let mut h = Sha256::new();
    h.update(format!("nesypr-features-v{CACHE_FORMAT}\n{base_sha}\n{layers:?}\n").as_bytes());
    h.update(format!("{prefix_len} {plan_start}\n").as_bytes());
    for t in tokens {
        h.update(t.to_le_bytes());
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    dir.join(format!("{hex}.bin"))
}

/// Reads a file written by [`write`]; a torn or foreign file is an error naming it.
pub fn read(path: &Path) -> Result<Features, TrainError> {
    let bytes = std::fs::read(path).map_err(|source| TrainError::Io {
        path: path.into(),
        source,
    })?;
    postcard::from_bytes_crc32(&bytes, CRC.digest()).map_err(|e| {
        TrainError::Data(format!(
            "{}: unreadable cached features ({e}); delete the file",
            path.display()
        ))
    })
}

/// Writes `f` to `path` (beside it first, then renamed, so a reader never sees half a
/// file).
pub fn write(path: &Path, f: &Features) -> Result<(), TrainError> {
    let io = |source| TrainError::Io {
        path: path.into(),
        source,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let bytes = postcard::to_allocvec_crc32(f, CRC.digest())
        .map_err(|e| TrainError::Data(format!("{}: {e}", path.display())))?;
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

static CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

#[cfg(test)]
mod tests {
    use super::*;

    fn features() -> Features {
        Features {
            plan_start: 3,
            prompt: vec![vec![1.0, 2.0], vec![3.0, -4.5]],
            plan: vec![0.25; 4],
            kv: vec![(vec![1.0], vec![2.0])],
            targets: vec![7, 9],
        }
    }

    #[test]
    fn round_trip_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = path(dir.path(), "abc", &[1, 2], 2, &[5, 6, 7, 8, 9], 3);
        assert_eq!(p, path(dir.path(), "abc", &[1, 2], 2, &[5, 6, 7, 8, 9], 3));
        assert_ne!(p, path(dir.path(), "abc", &[1, 2], 2, &[5, 6, 7, 8, 10], 3));
        assert_ne!(p, path(dir.path(), "abc", &[2], 2, &[5, 6, 7, 8, 9], 3));
        write(&p, &features()).unwrap();
        let back = read(&p).unwrap();
        assert_eq!(back.prompt, features().prompt);
        assert_eq!(back.kv, features().kv);
        assert_eq!(back.targets, features().targets);
        // A torn file is refused, naming it.
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 3]).unwrap();
        let e = read(&p).err().unwrap().to_string();
        assert!(e.contains(".bin"), "{e}");
    }
}
