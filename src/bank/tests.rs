//! Tests of the banks against plain reference models: a VecDeque per bank for capacity,
//! eviction and duplicates, brute-force f64 cosines on the decoded vectors for
//! reconstruction, and in-memory banks for the bank file's round trip and crash recovery.

use std::collections::VecDeque;

use proptest::prelude::*;

use super::*;

/// A deterministic stream of numbers (splitmix64), so that a failing case is reproducible
/// from the seeds proptest prints.
struct Mix(u64);

impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    fn unit_f32(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
}

fn book(seed: u64, units: usize, dim: usize) -> Vec<f32> {
    let mut m = Mix(seed);
    (0..units * dim).map(|_| m.unit_f32()).collect()
}

/// A runtime procedure whose indices are drawn from the first `spread` units, so that small
/// spreads give many duplicates and near-duplicates.
fn procedure(m: &mut Mix, shape: &Shape, spread: usize) -> Vec<u8> {
    let spread = spread.clamp(1, shape.units);
    (0..shape.procedure_len())
        .map(|_| m.below(spread) as u8)
        .collect()
}

fn shape_strategy() -> impl Strategy<Value = Shape> {
    (
        1usize..=12,
        1usize..=3,
        1usize..=4,
        1usize..=10,
        1usize..=3,
        1usize..=6,
        1usize..=6,
    )
        .prop_map(
            |(units, unit_dim, chunks, slots, layers, capacity_plus, capacity_minus)| Shape {
                units,
                unit_dim,
                chunks,
                slots,
                layers,
                capacity_plus,
                capacity_minus,
            },
        )
}

fn banks(shape: Shape, seed: u64, threshold: f32) -> Banks {
    let gram = Gram::from_book(
        &book(seed, shape.units, shape.unit_dim),
        shape.units,
        shape.unit_dim,
    )
    .unwrap();
    Banks::in_memory(shape, gram, threshold).unwrap()
}

/// The reference: a FIFO queue per bank with duplicate suppression.
struct Model {
    shape: Shape,
    queues: Vec<VecDeque<Vec<u8>>>,
}

impl Model {
    fn new(shape: Shape) -> Self {
        Self {
            shape,
            queues: vec![VecDeque::new(); shape.layers * 2],
        }
    }

    fn insert(&mut self, polarity: Polarity, procedure: &[u8]) -> (usize, usize, usize) {
        let (mut stored, mut duplicates, mut evicted) = (0, 0, 0);
        let per_layer = self.shape.slots * self.shape.chunks;
        for layer in 0..self.shape.layers {
            let queue = &mut self.queues[layer * 2 + polarity as usize];
            for tuple in procedure[layer * per_layer..][..per_layer].chunks(self.shape.chunks) {
                if queue.iter().any(|e| e == tuple) {
                    duplicates += 1;
                    continue;
                }
                if queue.len() == self.shape.capacity(polarity) {
                    queue.pop_front();
                    evicted += 1;
                }
                queue.push_back(tuple.to_vec());
                stored += 1;
            }
        }
        (stored, duplicates, evicted)
    }

    fn assert_matches(&self, banks: &Banks) {
        for layer in 0..self.shape.layers {
            for polarity in [Polarity::Plus, Polarity::Minus] {
                let got: Vec<&[u8]> = banks.entries(layer, polarity).collect();
                let want: Vec<&[u8]> = self.queues[layer * 2 + polarity as usize]
                    .iter()
                    .map(Vec::as_slice)
                    .collect();
                assert_eq!(got, want, "layer {layer} {polarity:?}");
                assert!(banks.len(layer, polarity) <= self.shape.capacity(polarity));
            }
        }
    }
}

fn polarity_of(bit: u64) -> Polarity {
    if bit & 1 == 0 {
        Polarity::Plus
    } else {
        Polarity::Minus
    }
}

fn cosine_f64(book: &[f32], dim: usize, a: &[u8], b: &[u8]) -> f64 {
    let vector = |t: &[u8]| -> Vec<f64> {
        t.iter()
            .flat_map(|&u| book[u as usize * dim..][..dim].iter().map(|&v| v as f64))
            .collect()
    };
    let (x, y) = (vector(a), vector(b));
    let dot: f64 = x.iter().zip(&y).map(|(p, q)| p * q).sum();
    let nx = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    let ny = y.iter().map(|v| v * v).sum::<f64>().sqrt();
    if nx == 0.0 || ny == 0.0 {
        0.0
    } else {
        dot / (nx * ny)
    }
}

proptest! {
    #[test]
    fn capacity_eviction_and_duplicates_follow_a_fifo_set(
        shape in shape_strategy(),
        seed in any::<u64>(),
        ops in proptest::collection::vec((any::<u64>(), 1usize..6), 0..40),
    ) {
        let mut banks = banks(shape, seed, DEFAULT_THRESHOLD);
        let mut model = Model::new(shape);
        for (i, &(op, spread)) in ops.iter().enumerate() {
            let mut m = Mix(op);
            let polarity = polarity_of(op);
            let p = procedure(&mut m, &shape, spread);
            let report = banks.insert(polarity, &p).unwrap();
            let (stored, duplicates, evicted) = model.insert(polarity, &p);
            prop_assert_eq!(report.seq, i as u64 + 1);
            prop_assert_eq!((report.stored, report.duplicates, report.evicted), (stored, duplicates, evicted));
            model.assert_matches(&banks);
        }
    }

    #[test]
    fn reconstruction_picks_the_most_similar_entry_at_or_above_the_threshold(
        shape in shape_strategy(),
        seed in any::<u64>(),
        threshold in prop_oneof![Just(DEFAULT_THRESHOLD), 0.2f32..1.0],
        ops in proptest::collection::vec((any::<u64>(), 1usize..13), 0..12),
        query_seed in any::<u64>(),
    ) {
        let mut banks = banks(shape, seed, threshold);
        let book = book(seed, shape.units, shape.unit_dim);
        for &(op, spread) in &ops {
            banks.insert(polarity_of(op), &procedure(&mut Mix(op), &shape, spread)).unwrap();
        }
        let r = procedure(&mut Mix(query_seed), &shape, shape.units);
        let mut out = Reconstruction::new(&shape);
        banks.reconstruct(&r, &mut out).unwrap();
        check_against_brute_force(&banks, &book, threshold, &r, &out)?;
    }

    #[test]
    fn a_bank_file_reopens_with_every_update(
        shape in shape_strategy(),
        seed in any::<u64>(),
        ops in proptest::collection::vec((any::<u64>(), 1usize..6), 0..16),
        reopen_at in 0usize..16,
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("banks");
        let fingerprint = [7u8; 32];
        let gram = || Gram::from_book(&book(seed, shape.units, shape.unit_dim), shape.units, shape.unit_dim).unwrap();
        let open = || Banks::open(&path, &fingerprint, shape, gram(), DEFAULT_THRESHOLD).unwrap();
        let mut file_banks = open();
        let mut model = Model::new(shape);
        for (i, &(op, spread)) in ops.iter().enumerate() {
            if i == reopen_at {
                drop(file_banks);
                file_banks = open();
                model.assert_matches(&file_banks);
            }
            let p = procedure(&mut Mix(op), &shape, spread);
            file_banks.insert(polarity_of(op), &p).unwrap();
            model.insert(polarity_of(op), &p);
        }
        drop(file_banks);
        let reopened = open();
        prop_assert_eq!(reopened.seq(), ops.len() as u64);
        model.assert_matches(&reopened);
    }
}

/// Checks `out` (the reconstruction of `r`) slot by slot against f64 cosines of the decoded
/// vectors: a match is the most similar entry and at or above υ; no match means none is.
fn check_against_brute_force(
    banks: &Banks,
    book: &[f32],
    threshold: f32,
    r: &[u8],
    out: &Reconstruction,
) -> Result<(), TestCaseError> {
    let shape = *banks.shape();
    let q = shape.chunks;
    let eps = 1e-4;
    for layer in 0..shape.layers {
        for polarity in [Polarity::Plus, Polarity::Minus] {
            for slot in 0..shape.slots {
                let at = (layer * shape.slots + slot) * q;
                let original = &r[at..at + q];
                let rebuilt = &out.procedure(polarity)[at..at + q];
                let best = banks
                    .entries(layer, polarity)
                    .map(|e| cosine_f64(book, shape.unit_dim, original, e))
                    .fold(f64::NEG_INFINITY, f64::max);
                match out.matched(layer, polarity, slot) {
                    Some(m) => {
                        let entry = banks.entry(layer, polarity, m.entry as usize);
                        let c = cosine_f64(book, shape.unit_dim, original, entry);
                        prop_assert_eq!(rebuilt, entry);
                        prop_assert!(c >= threshold as f64 - eps, "matched below υ: {}", c);
                        prop_assert!(c >= best - eps, "matched {} but {} exists", c, best);
                        prop_assert!((m.cosine as f64 - c).abs() < eps);
                    }
                    None => {
                        prop_assert_eq!(rebuilt, original);
                        prop_assert!(best < threshold as f64 + eps, "missed {} ≥ υ", best);
                    }
                }
            }
        }
    }
    Ok(())
}

#[test]
fn reconstruction_on_a_smollm2_shape_matches_brute_force() {
    // K=256, d=32, q=18, S=8, two layers; banks of random procedures plus variants of the
    // query with one or two units of each composite procedure changed, whose cosines fall on both sides of υ = 0.95.
    let shape = Shape {
        units: 256,
        unit_dim: 32,
        chunks: 18,
        slots: 8,
        layers: 2,
        capacity_plus: 1024,
        capacity_minus: 512,
    };
    let book = book(42, shape.units, shape.unit_dim);
    let gram = Gram::from_book(&book, shape.units, shape.unit_dim).unwrap();
    let mut banks = Banks::in_memory(shape, gram, DEFAULT_THRESHOLD).unwrap();
    let mut m = Mix(9);
    let r = procedure(&mut m, &shape, 256);
    let (mut near, mut far) = (0, 0);
    for event in 0..150 {
        let mut p = procedure(&mut m, &shape, 256);
        if event % 10 == 0 {
            p.copy_from_slice(&r);
            for tuple in p.chunks_mut(shape.chunks) {
                for _ in 0..1 + m.below(2) {
                    tuple[m.below(shape.chunks)] = m.below(256) as u8;
                }
            }
        }
        let polarity = polarity_of(event / 10);
        banks.insert(polarity, &p).unwrap();
    }
    let mut out = Reconstruction::new(&shape);
    banks.reconstruct(&r, &mut out).unwrap();
    check_against_brute_force(&banks, &book, DEFAULT_THRESHOLD, &r, &out).unwrap();
    for polarity in [Polarity::Plus, Polarity::Minus] {
        let matched = out.matched_count(polarity);
        near += matched;
        far += shape.layers * shape.slots - matched;
    }
    assert!(near > 0 && far > 0, "{near} slots matched, {far} did not");
}

#[test]
fn nothing_below_the_threshold_is_taken() {
    // Units in 2-D: u0 = (1, 0); u1 = (1, 0.1), cos(u0, u1) ≈ 0.995; u2 = (1, 0.5), ≈ 0.894.
    let shape = Shape {
        units: 3,
        unit_dim: 2,
        chunks: 1,
        slots: 1,
        layers: 1,
        capacity_plus: 4,
        capacity_minus: 4,
    };
    let gram = Gram::from_book(&[1.0, 0.0, 1.0, 0.1, 1.0, 0.5], 3, 2).unwrap();
    let mut banks = Banks::in_memory(shape, gram, DEFAULT_THRESHOLD).unwrap();
    let mut out = Reconstruction::new(&shape);
    banks.insert(Polarity::Plus, &[2]).unwrap();
    banks.insert(Polarity::Minus, &[2]).unwrap();
    banks.reconstruct(&[0], &mut out).unwrap();
    assert_eq!(out.procedure(Polarity::Plus), &[0], "0.894 < υ keeps c_i");
    assert_eq!(out.matched(0, Polarity::Plus, 0), None);
    banks.insert(Polarity::Plus, &[1]).unwrap();
    banks.reconstruct(&[0], &mut out).unwrap();
    assert_eq!(
        out.procedure(Polarity::Plus),
        &[1],
        "0.995 ≥ υ takes the entry"
    );
    assert_eq!(out.procedure(Polarity::Minus), &[0], "M- has nothing ≥ υ");
    let m = out.matched(0, Polarity::Plus, 0).unwrap();
    assert_eq!((m.entry, (m.cosine * 1000.0).round()), (1, 995.0));
    assert_eq!(out.matched_count(Polarity::Plus), 1);
}

#[test]
fn bad_procedures_are_refused() {
    let shape = Shape {
        units: 4,
        unit_dim: 1,
        chunks: 2,
        slots: 2,
        layers: 1,
        capacity_plus: 2,
        capacity_minus: 2,
    };
    let mut banks = banks(shape, 1, DEFAULT_THRESHOLD);
    let mut out = Reconstruction::new(&shape);
    assert!(matches!(
        banks.reconstruct(&[0, 1, 2], &mut out),
        Err(BankError::BadProcedure { .. })
    ));
    assert!(matches!(
        banks.insert(Polarity::Plus, &[0, 1, 2, 4]),
        Err(BankError::BadProcedure { .. })
    ));
    assert!(banks.is_empty());
    let other = Shape { slots: 3, ..shape };
    assert!(matches!(
        banks.reconstruct(&[0; 4], &mut Reconstruction::new(&other)),
        Err(BankError::BadProcedure { .. })
    ));
    let gram = || Gram::from_book(&[1.0; 4], 4, 1).unwrap();
    assert!(matches!(
        Banks::in_memory(
            Shape {
                capacity_minus: 0,
                ..shape
            },
            gram(),
            0.95
        ),
        Err(BankError::BadShape { .. })
    ));
    assert!(matches!(
        Banks::in_memory(shape, gram(), 1.5),
        Err(BankError::BadThreshold(_))
    ));
}

mod persisted {
    use super::*;

    const SHAPE: Shape = Shape {
        units: 8,
        unit_dim: 2,
        chunks: 2,
        slots: 3,
        layers: 2,
        capacity_plus: 4,
        capacity_minus: 3,
    };
    const FINGERPRINT: Fingerprint = [3; 32];

    fn gram() -> Gram {
        Gram::from_book(&book(5, 8, 2), 8, 2).unwrap()
    }

    fn open(path: &Path) -> Result<Banks, BankError> {
        Banks::open(path, &FINGERPRINT, SHAPE, gram(), DEFAULT_THRESHOLD)
    }

    fn events(n: u64) -> Vec<(Polarity, Vec<u8>)> {
        (1..=n)
            .map(|i| {
                let mut m = Mix(i);
                (polarity_of(i / 2), procedure(&mut m, &SHAPE, 8))
            })
            .collect()
    }

    #[test]
    fn an_uncommitted_event_is_invisible_and_never_comes_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("banks");
        let evs = events(3);
        let mut banks = open(&path).unwrap();
        for (p, r) in &evs {
            assert!(banks.insert(*p, r).unwrap().stored > 0);
        }
        drop(banks);
        // Event 3's commit went to commit copy 0 (1 → copy 0, 2 → copy 1, 3 → copy 0):
        // erase it, as if the process died after writing event 3's records.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[256..320].fill(0);
        std::fs::write(&path, &bytes).unwrap();

        let mut model = Model::new(SHAPE);
        for (p, r) in &evs[..2] {
            model.insert(*p, r);
        }
        let mut banks = open(&path).unwrap();
        assert_eq!(banks.seq(), 2);
        model.assert_matches(&banks);
        // A new event 3 that stores nothing commits number 3 again: the old event 3's
        // records (stamped 3) must have been scrubbed, or they would now count.
        let (p, r) = &evs[0];
        assert_eq!(banks.insert(*p, r).unwrap().stored, 0);
        drop(banks);
        let banks = open(&path).unwrap();
        assert_eq!(banks.seq(), 3);
        model.assert_matches(&banks);
    }

    #[test]
    fn torn_records_and_a_torn_commit_are_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("banks");
        let mut banks = open(&path).unwrap();
        let evs = events(7);
        let mut model = Model::new(SHAPE);
        for (p, r) in &evs[..6] {
            banks.insert(*p, r).unwrap();
            model.insert(*p, r);
        }
        let before = std::fs::read(&path).unwrap();
        let (p, r) = &evs[6];
        assert!(banks.insert(*p, r).unwrap().stored > 0);
        drop(banks);
        let after = std::fs::read(&path).unwrap();
        let record = crate::bank::file::record_size(SHAPE.chunks);
        let changed: Vec<usize> = (4096..after.len())
            .step_by(record)
            .filter(|&at| before[at..at + record] != after[at..at + record])
            .collect();
        assert!(!changed.is_empty());
        // Killed while writing event 7's records: each half written, no commit.
        let mut torn = before.clone();
        for &at in &changed {
            torn[at..at + record / 2].copy_from_slice(&after[at..at + record / 2]);
        }
        std::fs::write(&path, &torn).unwrap();
        let banks = open(&path).unwrap();
        assert_eq!(banks.seq(), 6);
        model.assert_matches(&banks);
        drop(banks);
        // Killed while writing event 7's commit: records whole, commit half written.
        let mut torn = after.clone();
        let commit = (256..384)
            .step_by(64)
            .find(|&at| before[at..at + 64] != after[at..at + 64])
            .unwrap();
        torn[commit + 4..commit + 64].copy_from_slice(&before[commit + 4..commit + 64]);
        std::fs::write(&path, &torn).unwrap();
        let banks = open(&path).unwrap();
        assert_eq!(banks.seq(), 6);
        model.assert_matches(&banks);
    }

    #[test]
    fn a_damaged_live_record_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("banks");
        let mut banks = open(&path).unwrap();
        banks.insert(Polarity::Plus, &events(1)[0].1).unwrap();
        drop(banks);
        let mut bytes = std::fs::read(&path).unwrap();
        let first_live = 4096;
        bytes[first_live + 3] ^= 0x40;
        std::fs::write(&path, &bytes).unwrap();
        let err = open(&path).err().unwrap();
        assert!(matches!(err, BankError::Corrupt { .. }), "{err}");
    }

    #[test]
    fn files_of_other_bundles_and_other_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("banks");
        drop(open(&path).unwrap());

        let err = Banks::open(&path, &[4; 32], SHAPE, gram(), 0.95)
            .err()
            .unwrap();
        assert!(matches!(err, BankError::OtherBundle { .. }));
        assert!(err.to_string().contains("fingerprint"), "{err}");
        let wider = Shape {
            capacity_plus: 5,
            ..SHAPE
        };
        let err = Banks::open(&path, &FINGERPRINT, wider, gram(), 0.95)
            .err()
            .unwrap();
        assert!(err.to_string().contains("capacities 4/3"), "{err}");

        let held = open(&path).unwrap();
        assert!(matches!(open(&path), Err(BankError::Locked { .. })));
        drop(held);

        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        assert!(matches!(open(&path), Err(BankError::Corrupt { .. })));

        let other = dir.path().join("other");
        std::fs::write(&other, vec![b'x'; 5000]).unwrap();
        assert!(matches!(open(&other), Err(BankError::NotABankFile { .. })));
        std::fs::write(&other, b"short").unwrap();
        assert!(matches!(open(&other), Err(BankError::NotABankFile { .. })));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Bytes overwritten anywhere in a bank file, and perhaps its end cut off: opening
        /// it gives banks or an error, never a panic; banks that open hold no event that was
        /// not committed, and take new feedback.
        #[test]
        fn any_damage_opens_or_is_refused(
            n in 0u64..6,
            damage in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
            cut in proptest::option::of(any::<prop::sample::Index>()),
        ) {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("banks");
            let mut banks = open(&path).unwrap();
            for (p, r) in &events(n) {
                banks.insert(*p, r).unwrap();
            }
            drop(banks);
            let mut bytes = std::fs::read(&path).unwrap();
            for (at, b) in &damage {
                let i = at.index(bytes.len());
                bytes[i] = *b;
            }
            if let Some(c) = cut {
                bytes.truncate(c.index(bytes.len()));
            }
            std::fs::write(&path, &bytes).unwrap();
            if let Ok(mut banks) = open(&path) {
                prop_assert!(banks.seq() <= n, "seq {} after {n} events", banks.seq());
                let (p, r) = &events(1)[0];
                let _ = banks.insert(*p, r);
            }
        }
    }
}
