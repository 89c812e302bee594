//! The procedure banks M+ and M- of contrastive planning (paper §4.2, Algorithm 2; DESIGN.md
//! D4): composite procedures of tasks that succeeded or failed, kept per memory layer in
//! fixed-capacity rings, matched against a plan's runtime procedure R to build R+ and R-, and
//! updated by task feedback, optionally persisted in a crash-safe bank file.
//!
//! A composite procedure is a tuple of q procedure-unit indices (one byte each, K ≤ 256);
//! R is L_mem × S such tuples, layer-major. Each (memory layer, polarity) pair has its own
//! ring; a slot of R is matched against every entry of its layer's bank, whatever slot the
//! entry came from (the paper's banks are sets of composite procedures; docs/bank.md says
//! why layers stay apart). All storage is allocated at construction.

mod file;
mod gram;
mod pending;
mod reconstruct;
mod ring;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};

pub use file::VERSION as FILE_VERSION;
pub use gram::Gram;
pub use pending::{Pending, TaskId};
pub use reconstruct::{Match, Reconstruction};

use file::BankFile;
use reconstruct::Scratch;
use ring::{Insert, Ring};

/// The paper's reconstruction threshold υ (Table "Hyperparameter settings").
pub const DEFAULT_THRESHOLD: f32 = 0.95;

/// K is at most 256 so that a unit index is one byte.
pub const MAX_UNITS: usize = 256;

/// Identifies the model bundle (memory modules + procedure-book) a bank file belongs to;
/// entries are indices into that bundle's book and mean nothing with another.
pub type Fingerprint = [u8; 32];

/// Errors of the procedure banks.
#[derive(Debug, thiserror::Error)]
pub enum BankError {
    #[error("bad bank shape: {what}")]
    BadShape { what: String },
    #[error("bad procedure-book: {what}")]
    BadBook { what: String },
    #[error("reconstruction threshold {0} is not in (0, 1]")]
    BadThreshold(f32),
    #[error("runtime procedure: {what}")]
    BadProcedure { what: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{path}: not a nesypr bank file; pass --banks a bank file or a path that does not exist yet"
    )]
    NotABankFile { path: PathBuf },
    #[error(
        "{path}: bank file format version {found}, this nesypr reads version {}; move it away to start empty banks",
        file::VERSION
    )]
    Version { path: PathBuf, found: u32 },
    #[error(
        "{path}: bank file of another bundle: {what}; its entries index another procedure-book, so delete it or pass --banks a new path to start empty banks for this bundle"
    )]
    OtherBundle { path: PathBuf, what: String },
    #[error(
        "{path}: corrupt bank file ({what}); it was not written by nesypr's bank writer, move it away to start empty banks"
    )]
    Corrupt { path: PathBuf, what: String },
    #[error("{path}: bank file is in use by another process")]
    Locked { path: PathBuf },
    #[error(
        "{path}: an earlier flush of this bank file failed, so later updates could not be made durable; reopen it (it holds every acknowledged update)"
    )]
    Poisoned { path: PathBuf },
    #[error("encoding a bank record: {0}")]
    Encode(String),
}

/// The banks' dimensions, fixed when they are made (from a bundle manifest).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    /// K: procedure-units in the book (≤ 256).
    pub units: usize,
    /// d: dimension of a procedure-unit.
    pub unit_dim: usize,
    /// q = D/d: units per composite procedure.
    pub chunks: usize,
    /// S: memory slots per layer (composite procedures in one layer's R).
    pub slots: usize,
    /// L_mem: memory layers.
    pub layers: usize,
    /// Entries of M+ per memory layer.
    pub capacity_plus: usize,
    /// Entries of M- per memory layer.
    pub capacity_minus: usize,
}

impl Shape {
    /// Unit indices in one runtime procedure R (L_mem × S × q).
    pub fn procedure_len(&self) -> usize {
        self.layers * self.slots * self.chunks
    }

    fn capacity(&self, polarity: Polarity) -> usize {
        match polarity {
            Polarity::Plus => self.capacity_plus,
            Polarity::Minus => self.capacity_minus,
        }
    }

    fn validate(&self) -> Result<(), BankError> {
        let checks = [
            ("K", self.units, MAX_UNITS),
            ("d", self.unit_dim, 1 << 16),
            ("q", self.chunks, 4096),
            ("S", self.slots, 4096),
            ("L_mem", self.layers, 256),
            ("capacity of M+", self.capacity_plus, 1 << 24),
            ("capacity of M-", self.capacity_minus, 1 << 24),
        ];
        for (name, value, max) in checks {
            if value == 0 || value > max {
                return Err(BankError::BadShape {
                    what: format!("{name} = {value}, must be in 1..={max}"),
                });
            }
        }
        Ok(())
    }
}

/// Which bank: M+ (procedures of successful tasks) or M- (of failed ones).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Polarity {
    Plus = 0,
    Minus = 1,
}

/// The environment's verdict on a task's plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Success,
    Failure,
}

/// What one feedback event changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FeedbackReport {
    /// The event's sequence number (1 for the first update a bank file ever got).
    pub seq: u64,
    /// Composite procedures newly stored.
    pub stored: usize,
    /// Composite procedures already in the bank (not stored again).
    pub duplicates: usize,
    /// Entries evicted (the oldest of a full bank) to make room.
    pub evicted: usize,
}

/// M+ and M- of every memory layer, the Gram table they are compared with, and the bank
/// file that keeps them (if any).
pub struct Banks {
    shape: Shape,
    gram: Gram,
    threshold: f32,
    /// [layer][polarity]
    rings: Box<[Ring]>,
    scratch: Scratch,
    file: Option<BankFile>,
    /// Events applied (the last event's number).
    seq: u64,
}

impl Banks {
    /// Empty banks that live only in this process.
    pub fn in_memory(shape: Shape, gram: Gram, threshold: f32) -> Result<Self, BankError> {
        shape.validate()?;
        if gram.units() != shape.units {
            return Err(BankError::BadShape {
                what: format!(
                    "the Gram table has {} units, the shape K = {}",
                    gram.units(),
                    shape.units
                ),
            });
        }
        if !(threshold > 0.0 && threshold <= 1.0) {
            return Err(BankError::BadThreshold(threshold));
        }
        let rings = (0..shape.layers)
            .flat_map(|_| [Polarity::Plus, Polarity::Minus])
            .map(|p| Ring::new(shape.chunks, shape.capacity(p)))
            .collect();
        Ok(Self {
            scratch: Scratch::new(&shape),
            shape,
            gram,
            threshold,
            rings,
            file: None,
            seq: 0,
        })
    }

    /// Banks kept in the bank file at `path`: loaded with every committed update if it
    /// exists, created empty if not. Refused if the file belongs to another bundle or shape,
    /// or another process has it open.
    pub fn open(
        path: &Path,
        fingerprint: &Fingerprint,
        shape: Shape,
        gram: Gram,
        threshold: f32,
    ) -> Result<Self, BankError> {
        let mut banks = Self::in_memory(shape, gram, threshold)?;
        let file = BankFile::open(path, &shape, fingerprint, &banks.gram, &mut banks.rings)?;
        banks.seq = file.committed();
        banks.file = Some(file);
        Ok(banks)
    }

    /// The dimensions the banks were made with.
    pub fn shape(&self) -> &Shape {
        &self.shape
    }

    /// The bank file, if the banks are persisted.
    pub fn path(&self) -> Option<&Path> {
        self.file.as_ref().map(BankFile::path)
    }

    /// The number of the last feedback event applied (0 when none ever was).
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// Entries in the bank of `polarity` at memory layer `layer` (< L_mem, else a panic,
    /// as for the other per-bank accessors: layers are the caller's own indices).
    pub fn len(&self, layer: usize, polarity: Polarity) -> usize {
        self.ring(layer, polarity).len()
    }

    /// True when no bank holds an entry.
    pub fn is_empty(&self) -> bool {
        self.rings.iter().all(|r| r.len() == 0)
    }

    /// The entries of one bank, oldest first: the next one evicted comes first.
    pub fn entries(&self, layer: usize, polarity: Polarity) -> impl Iterator<Item = &[u8]> {
        let ring = self.ring(layer, polarity);
        ring.slots_oldest_first().map(|s| ring.entry(s))
    }

    /// The entry in bank slot `slot` (as named by a `Match`).
    pub fn entry(&self, layer: usize, polarity: Polarity, slot: usize) -> &[u8] {
        self.ring(layer, polarity).entry(slot)
    }

    fn ring(&self, layer: usize, polarity: Polarity) -> &Ring {
        &self.rings[layer * 2 + polarity as usize]
    }

    /// Builds R+ and R- of runtime procedure `r` (L_mem × S × q unit indices) into `out`
    /// (paper Eq. 10): every composite procedure is replaced by the most similar entry of
    /// its layer's bank if that cosine is ≥ υ, and kept otherwise.
    pub fn reconstruct(&mut self, r: &[u8], out: &mut Reconstruction) -> Result<(), BankError> {
        self.check_procedure(r)?;
        if !out.fits(&self.shape) {
            return Err(BankError::BadProcedure {
                what: "the reconstruction was made for another shape".into(),
            });
        }
        let per_layer = self.shape.slots * self.shape.chunks;
        for layer in 0..out.layers() {
            reconstruct::reconstruct_layer(
                &self.gram,
                self.threshold,
                layer,
                &r[layer * per_layer..][..per_layer],
                [&self.rings[layer * 2], &self.rings[layer * 2 + 1]],
                &mut self.scratch,
                out,
            );
        }
        Ok(())
    }

    /// Algorithm 2's update after a task: on success M+ ∪= R+, on failure M- ∪= R-. When
    /// this returns Ok and the banks have a file, the update survives a crash.
    pub fn feedback(
        &mut self,
        outcome: Outcome,
        reconstruction: &Reconstruction,
    ) -> Result<FeedbackReport, BankError> {
        match outcome {
            Outcome::Success => {
                self.insert(Polarity::Plus, reconstruction.procedure(Polarity::Plus))
            }
            Outcome::Failure => {
                self.insert(Polarity::Minus, reconstruction.procedure(Polarity::Minus))
            }
        }
    }

    /// Adds every composite procedure of `procedure` (L_mem × S × q) to its layer's bank of
    /// `polarity` as one event: exact duplicates are skipped, a full bank evicts its oldest
    /// entry. The event is atomic in the bank file: after a crash it is there whole or not.
    /// If making it durable fails, the banks in memory keep it but refuse later updates
    /// (`BankError::Poisoned`); reopening the file gives every acknowledged update.
    pub fn insert(
        &mut self,
        polarity: Polarity,
        procedure: &[u8],
    ) -> Result<FeedbackReport, BankError> {
        self.check_procedure(procedure)?;
        if let Some(file) = &self.file {
            file.check_usable()?;
        }
        let seq = self.seq + 1;
        let mut report = FeedbackReport {
            seq,
            ..FeedbackReport::default()
        };
        let per_layer = self.shape.slots * self.shape.chunks;
        for layer in 0..self.shape.layers {
            let bank = layer * 2 + polarity as usize;
            let tuples =
                procedure[layer * per_layer..][..per_layer].chunks_exact(self.shape.chunks);
            for tuple in tuples {
                let inverse_norm = self.gram.inverse_norm(tuple);
                match self.rings[bank].insert(tuple, inverse_norm) {
                    Insert::Duplicate => report.duplicates += 1,
                    Insert::Stored {
                        slot,
                        order,
                        evicted,
                    } => {
                        report.stored += 1;
                        report.evicted += usize::from(evicted);
                        if let Some(file) = &mut self.file {
                            file.write(seq, bank, slot, order, tuple)?;
                        }
                    }
                }
            }
        }
        if let Some(file) = &mut self.file {
            file.commit(seq)?;
        }
        self.seq = seq;
        Ok(report)
    }

    fn check_procedure(&self, r: &[u8]) -> Result<(), BankError> {
        let s = &self.shape;
        if r.len() != s.procedure_len() {
            return Err(BankError::BadProcedure {
                what: format!(
                    "{} unit indices, expected L_mem × S × q = {} × {} × {} = {}",
                    r.len(),
                    s.layers,
                    s.slots,
                    s.chunks,
                    s.procedure_len()
                ),
            });
        }
        if let Some(i) = r.iter().position(|&u| u as usize >= s.units) {
            return Err(BankError::BadProcedure {
                what: format!(
                    "unit index {} at position {i} is not below K = {}",
                    r[i], s.units
                ),
            });
        }
        Ok(())
    }
}
