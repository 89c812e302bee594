//! The bank file: M+ and M- of every memory layer persisted in a memory-mapped file that a
//! process killed at any instant leaves loadable with every acknowledged update
//! (docs/bank.md gives the format and the argument).
//!
//! Layout (little-endian): magic and version; a header (postcard + CRC-32) with the bundle
//! fingerprint and the shape; two commit records (postcard + CRC-32) holding the sequence
//! number of the last committed feedback event; then, from byte 4096, two copies of a
//! fixed-size record per bank slot. An event writes its slots into the copy that is not
//! live, stamped with the event's number, then commits that number in the older commit
//! record. A copy counts only if its CRC holds and its stamp is committed, so a torn record
//! or a half-written event is invisible, and the live copies still hold the state before it.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

use crc::{CRC_32_ISCSI, Crc};
use memmap2::MmapMut;
use serde::{Deserialize, Serialize};

use super::gram::Gram;
use super::ring::Ring;
use super::{BankError, Fingerprint, Shape};

const MAGIC: &[u8; 8] = b"NSYPBANK";
/// The format version this build reads and writes.
pub const VERSION: u32 = 1;
const HEADER_AT: usize = 16;
const HEADER_END: usize = 256;
const COMMIT_AT: [usize; 2] = [256, 320];
const COMMIT_SIZE: usize = 64;
const RECORDS_AT: usize = 4096;

static CRC: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

#[derive(Serialize, Deserialize, Debug, PartialEq, Eq, Clone, Copy)]
struct Header {
    fingerprint: Fingerprint,
    units: u32,
    unit_dim: u32,
    chunks: u32,
    slots: u32,
    layers: u32,
    capacity_plus: u32,
    capacity_minus: u32,
}

impl Header {
    fn of(shape: &Shape, fingerprint: &Fingerprint) -> Self {
        // Shape::validate bounds every field far below u32::MAX.
        let n = |v: usize| v as u32;
        Self {
            fingerprint: *fingerprint,
            units: n(shape.units),
            unit_dim: n(shape.unit_dim),
            chunks: n(shape.chunks),
            slots: n(shape.slots),
            layers: n(shape.layers),
            capacity_plus: n(shape.capacity_plus),
            capacity_minus: n(shape.capacity_minus),
        }
    }

    fn describe(&self) -> String {
        format!(
            "K={} d={} q={} S={} L_mem={} capacities {}/{}",
            self.units,
            self.unit_dim,
            self.chunks,
            self.slots,
            self.layers,
            self.capacity_plus,
            self.capacity_minus
        )
    }
}

#[derive(Serialize, Deserialize)]
struct Commit {
    seq: u64,
}

/// One stored entry: the event that wrote it, its entry number in its ring, its tuple.
#[derive(Serialize, Deserialize)]
struct Record<'a> {
    stamp: u64,
    order: u64,
    #[serde(borrow)]
    tuple: &'a [u8],
}

/// Bytes of a record: two u64 varints (≤ 10 each), the tuple's length varint (≤ 2 for
/// q < 16384) and bytes, the CRC; rounded up to 8.
pub(crate) fn record_size(chunks: usize) -> usize {
    (10 + 10 + 2 + chunks + 4).next_multiple_of(8)
}

/// An open, exclusively locked bank file.
pub(crate) struct BankFile {
    path: PathBuf,
    map: MmapMut,
    /// Held for the lock: released when the file is closed.
    _file: File,
    record_size: usize,
    /// First slot of each bank ([layer][polarity]) in the file's slot order.
    bank_base: Box<[usize]>,
    /// Stamp of each record copy (0: empty or not valid).
    stamps: Box<[u64]>,
    commit_seqs: [u64; 2],
    /// Written but not yet flushed byte range of the records.
    dirty: Option<(usize, usize)>,
    /// Set when a flush failed: the mapping may no longer match what is durable.
    poisoned: bool,
}

impl BankFile {
    /// Opens `path` (creating an empty bank file if it does not exist), checks it was made for
    /// this bundle and shape, and fills `rings` ([layer][polarity]) with its committed state.
    pub(crate) fn open(
        path: &Path,
        shape: &Shape,
        fingerprint: &Fingerprint,
        gram: &Gram,
        rings: &mut [Ring],
    ) -> Result<Self, BankError> {
        let io = |source| BankError::Io {
            path: path.to_owned(),
            source,
        };
        let header = Header::of(shape, fingerprint);
        let record_size = record_size(shape.chunks);
        let bank_base: Box<[usize]> = rings
            .iter()
            .scan(0, |base, r| {
                let b = *base;
                *base += r.capacity();
                Some(b)
            })
            .collect();
        let total_slots: usize = rings.iter().map(Ring::capacity).sum();
        let size = RECORDS_AT + total_slots * 2 * record_size;
        if !path.exists() {
            create(path, &header, size).map_err(io)?;
        }
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                return Err(BankError::Locked {
                    path: path.to_owned(),
                });
            }
            Err(TryLockError::Error(e)) => return Err(io(e)),
        }
        let len = file.metadata().map_err(io)?.len();
        if len < RECORDS_AT as u64 {
            return Err(BankError::NotABankFile {
                path: path.to_owned(),
            });
        }
        // SAFETY: the file is locked exclusively by this process for as long as the mapping
        // lives; a process that ignores the lock and changes the file is outside the contract.
        let map = unsafe { MmapMut::map_mut(&file) }.map_err(io)?;
        check_header(path, &map, &header)?;
        if len != size as u64 {
            return Err(BankError::Corrupt {
                path: path.to_owned(),
                what: format!("{len} bytes where its shape needs {size}"),
            });
        }
        let mut this = Self {
            path: path.to_owned(),
            map,
            _file: file,
            record_size,
            bank_base,
            stamps: vec![0; total_slots * 2].into_boxed_slice(),
            commit_seqs: [0; 2],
            dirty: None,
            poisoned: false,
        };
        this.load(shape, gram, rings)?;
        Ok(this)
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// The number of the last committed event (0 for a new file).
    pub(crate) fn committed(&self) -> u64 {
        self.commit_seqs[0].max(self.commit_seqs[1])
    }

    /// Writes the entry now in `slot` of bank `bank` as part of event `seq` (not yet visible).
    pub(crate) fn write(
        &mut self,
        seq: u64,
        bank: usize,
        slot: usize,
        order: u64,
        tuple: &[u8],
    ) -> Result<(), BankError> {
        self.check_usable()?;
        let index = (self.bank_base[bank] + slot) * 2;
        let [s0, s1] = [self.stamps[index], self.stamps[index + 1]];
        // The copy this event already wrote, else the older one: never the live copy.
        let copy = if s0 == seq {
            0
        } else if s1 == seq {
            1
        } else {
            usize::from(s1 < s0)
        };
        let at = RECORDS_AT + (index + copy) * self.record_size;
        let buf = &mut self.map[at..at + self.record_size];
        let record = Record {
            stamp: seq,
            order,
            tuple,
        };
        let used = postcard::to_slice_crc32(&record, buf, CRC.digest())
            .map_err(|e| BankError::Encode(e.to_string()))?
            .len();
        buf[used..].fill(0);
        self.stamps[index + copy] = seq;
        let end = at + self.record_size;
        self.dirty = Some(match self.dirty {
            Some((a, b)) => (a.min(at), b.max(end)),
            None => (at, end),
        });
        Ok(())
    }

    /// Makes event `seq` durable: flushes its records, then writes and flushes its commit.
    /// When this returns Ok the event survives a crash of the process or the machine.
    pub(crate) fn commit(&mut self, seq: u64) -> Result<(), BankError> {
        self.check_usable()?;
        if let Some((a, b)) = self.dirty.take() {
            self.flush(a, b - a)?;
        }
        let copy = usize::from(self.commit_seqs[1] < self.commit_seqs[0]);
        let at = COMMIT_AT[copy];
        let buf = &mut self.map[at..at + COMMIT_SIZE];
        let used = postcard::to_slice_crc32(&Commit { seq }, buf, CRC.digest())
            .map_err(|e| BankError::Encode(e.to_string()))?
            .len();
        buf[used..].fill(0);
        self.commit_seqs[copy] = seq;
        self.flush(at, COMMIT_SIZE)
    }

    fn flush(&mut self, at: usize, len: usize) -> Result<(), BankError> {
        self.map.flush_range(at, len).map_err(|source| {
            self.poisoned = true;
            BankError::Io {
                path: self.path.clone(),
                source,
            }
        })
    }

    pub(crate) fn check_usable(&self) -> Result<(), BankError> {
        if self.poisoned {
            return Err(BankError::Poisoned {
                path: self.path.clone(),
            });
        }
        Ok(())
    }

    /// Reads the committed state into the rings and zeroes every copy that is not part of
    /// it (torn, or written by an event that never committed), so that no later commit can
    /// make such a copy visible.
    fn load(&mut self, shape: &Shape, gram: &Gram, rings: &mut [Ring]) -> Result<(), BankError> {
        for (copy, &at) in COMMIT_AT.iter().enumerate() {
            self.commit_seqs[copy] =
                postcard::from_bytes_crc32::<Commit>(&self.map[at..at + COMMIT_SIZE], CRC.digest())
                    .map(|c| c.seq)
                    .unwrap_or(0);
        }
        let committed = self.committed();
        let mut scrubbed = false;
        for (bank, ring) in rings.iter_mut().enumerate() {
            let capacity = ring.capacity() as u64;
            let (mut next, mut oldest, mut occupied) = (0u64, u64::MAX, 0u64);
            for slot in 0..ring.capacity() {
                let index = (self.bank_base[bank] + slot) * 2;
                let mut live: Option<(usize, u64)> = None;
                for copy in 0..2 {
                    let at = RECORDS_AT + (index + copy) * self.record_size;
                    let bytes = &self.map[at..at + self.record_size];
                    let stamp = match postcard::from_bytes_crc32::<Record>(bytes, CRC.digest()) {
                        Ok(r) if r.stamp > 0 && r.stamp <= committed => r.stamp,
                        _ => 0,
                    };
                    self.stamps[index + copy] = stamp;
                    if stamp == 0 {
                        if bytes.iter().any(|&b| b != 0) {
                            self.map[at..at + self.record_size].fill(0);
                            scrubbed = true;
                        }
                    } else if live.is_none_or(|(_, s)| stamp > s) {
                        live = Some((copy, stamp));
                    }
                }
                let Some((copy, _)) = live else { continue };
                let at = RECORDS_AT + (index + copy) * self.record_size;
                let corrupt = |what: String| BankError::Corrupt {
                    path: self.path.clone(),
                    what,
                };
                let record = postcard::from_bytes_crc32::<Record>(
                    &self.map[at..at + self.record_size],
                    CRC.digest(),
                )
                .map_err(|e| corrupt(e.to_string()))?;
                if record.tuple.len() != shape.chunks
                    || record.tuple.iter().any(|&u| u as usize >= shape.units)
                    || record.order % capacity != slot as u64
                {
                    return Err(corrupt(format!(
                        "record of bank {bank} slot {slot} does not fit the shape"
                    )));
                }
                next = next.max(record.order + 1);
                oldest = oldest.min(record.order);
                occupied += 1;
                ring.restore_slot(slot, record.tuple, gram.inverse_norm(record.tuple));
            }
            // After `next` inserts a ring holds exactly the last min(next, capacity) entries,
            // entry n in slot n mod capacity; anything else is no state it can reach.
            let expected = next.min(capacity);
            if occupied != expected || (occupied > 0 && oldest < next - expected) {
                return Err(BankError::Corrupt {
                    path: self.path.clone(),
                    what: format!(
                        "bank {bank} holds {occupied} entries that are not the last {expected} of a ring"
                    ),
                });
            }
            ring.restore_next(next);
        }
        if scrubbed {
            let len = self.map.len() - RECORDS_AT;
            self.flush(RECORDS_AT, len)?;
        }
        Ok(())
    }
}

/// Writes a new, empty bank file next to `path` and links it into place, so that a crash
/// while creating leaves either no bank file or a complete one (and at worst a stray
/// `<name>.tmp<pid>`).
fn create(path: &Path, header: &Header, size: usize) -> std::io::Result<()> {
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(format!(".tmp{}", std::process::id()));
    let tmp = path.with_file_name(name);
    let mut head = vec![0u8; RECORDS_AT];
    head[..8].copy_from_slice(MAGIC);
    head[8..12].copy_from_slice(&VERSION.to_le_bytes());
    postcard::to_slice_crc32(header, &mut head[HEADER_AT..HEADER_END], CRC.digest())
        .map_err(|e| std::io::Error::other(e.to_string()))?;
    let mut file = File::create(&tmp)?;
    file.write_all(&head)?;
    // Real zeros rather than a sparse tail: a write through the mapping into a hole can fail
    // later (a full disk) with a signal instead of an error.
    let zeros = vec![0u8; 1 << 16];
    let mut left = size - RECORDS_AT;
    while left > 0 {
        let n = left.min(zeros.len());
        file.write_all(&zeros[..n])?;
        left -= n;
    }
    file.sync_all()?;
    drop(file);
    // A hard link never replaces an existing file: if another process created the bank
    // file meanwhile, its file (maybe already holding updates) wins and ours is dropped.
    let linked = std::fs::hard_link(&tmp, path);
    std::fs::remove_file(&tmp)?;
    match linked {
        Err(e) if e.kind() != std::io::ErrorKind::AlreadyExists => return Err(e),
        _ => {}
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

fn check_header(path: &Path, map: &[u8], expected: &Header) -> Result<(), BankError> {
    if &map[..8] != MAGIC {
        return Err(BankError::NotABankFile {
            path: path.to_owned(),
        });
    }
    let mut version = [0u8; 4];
    version.copy_from_slice(&map[8..12]);
    let version = u32::from_le_bytes(version);
    if version != VERSION {
        return Err(BankError::Version {
            path: path.to_owned(),
            found: version,
        });
    }
    let found: Header = postcard::from_bytes_crc32(&map[HEADER_AT..HEADER_END], CRC.digest())
        .map_err(|e| BankError::Corrupt {
            path: path.to_owned(),
            what: format!("header: {e}"),
        })?;
    if found.fingerprint != expected.fingerprint {
        return Err(BankError::OtherBundle {
            path: path.to_owned(),
            what: format!(
                "bundle fingerprint {} (this bundle: {})",
                hex(&found.fingerprint),
                hex(&expected.fingerprint)
            ),
        });
    }
    if found != *expected {
        return Err(BankError::OtherBundle {
            path: path.to_owned(),
            what: format!(
                "shape {} (this bundle: {})",
                found.describe(),
                expected.describe()
            ),
        });
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
