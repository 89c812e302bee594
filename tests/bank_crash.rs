//! Crash safety of the bank file with real processes: a writer (this test binary re-run with
//! NESYPR_BANK_CRASH_FILE set) applies a deterministic stream of feedback events and prints
//! `ack N` after event N is acknowledged; the test kills it with SIGKILL at random points,
//! many times, and after every kill checks that the file loads and holds exactly the first
//! N or N+1 events (every acknowledged one, plus at most the one in flight), and is the same
//! as a replay of them.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use nesypr::bank::{Banks, DEFAULT_THRESHOLD, Fingerprint, Gram, Polarity, Shape};

const ENV: &str = "NESYPR_BANK_CRASH_FILE";
const ROUNDS: usize = 120;

// Small capacities, so that the rings wrap and evict all the time.
const SHAPE: Shape = Shape {
    units: 16,
    unit_dim: 4,
    chunks: 3,
    slots: 4,
    layers: 2,
    capacity_plus: 5,
    capacity_minus: 3,
};
const FINGERPRINT: Fingerprint = [0xA5; 32];

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn gram() -> Gram {
    let book: Vec<f32> = (0..SHAPE.units * SHAPE.unit_dim)
        .map(|i| (mix(i as u64) % 2001) as f32 / 1000.0 - 1.0)
        .collect();
    Gram::from_book(&book, SHAPE.units, SHAPE.unit_dim).expect("book")
}

/// Event n of the stream: a polarity and a runtime procedure drawn from few units, so that
/// duplicates are common.
fn event(n: u64) -> (Polarity, Vec<u8>) {
    let polarity = if mix(n) & 1 == 0 {
        Polarity::Plus
    } else {
        Polarity::Minus
    };
    let r = (0..SHAPE.procedure_len() as u64)
        .map(|i| (mix(n.wrapping_mul(1000).wrapping_add(i)) % 6) as u8)
        .collect();
    (polarity, r)
}

fn open(path: &Path) -> Banks {
    Banks::open(path, &FINGERPRINT, SHAPE, gram(), DEFAULT_THRESHOLD)
        .unwrap_or_else(|e| panic!("the bank file must load after a kill: {e}"))
}

/// The writer process: continues the stream from what the file holds, until killed. Not a
/// test of its own: it does nothing unless `a_writer_killed_at_any_point…` re-runs this
/// binary with the bank file's path in the environment.
#[test]
fn crash_writer() {
    let Some(path) = std::env::var_os(ENV) else {
        return;
    };
    // libtest has written `test crash_writer ... ` without a newline: end that line, or the
    // first `ack` would not start its line and would not be read back.
    println!();
    let mut banks = open(Path::new(&path));
    for n in banks.seq() + 1..=1_000_000 {
        let (polarity, r) = event(n);
        banks.insert(polarity, &r).expect("insert");
        println!("ack {n}");
    }
}

#[test]
fn a_writer_killed_at_any_point_leaves_every_acknowledged_update() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("banks");
    let exe = std::env::current_exe().expect("test binary");
    let mut rng = 0x5EED_u64;
    let mut acknowledged = 0u64;
    let mut in_flight_seen = 0;
    for round in 0..ROUNDS {
        rng = mix(rng);
        let wait_acks = rng % 8;
        let extra_us = (rng >> 8) % 3000;
        let mut child = Command::new(&exe)
            .args(["--exact", "crash_writer", "--nocapture", "--test-threads=1"])
            .env(ENV, &path)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn the writer");
        let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
        let mut seen = 0;
        let mut last = acknowledged;
        // Wait for a few acknowledgements (0 kills it while it starts, creates or loads),
        // then a random extra while it keeps writing.
        while seen < wait_acks {
            match lines.next() {
                Some(Ok(line)) => {
                    if let Some(n) = line.strip_prefix("ack ") {
                        last = n.parse().expect("ack number");
                        seen += 1;
                    }
                }
                _ => break,
            }
        }
        std::thread::sleep(Duration::from_micros(extra_us));
        child.kill().expect("SIGKILL the writer");
        child.wait().expect("reap the writer");
        for line in lines.map_while(Result::ok) {
            if let Some(n) = line.strip_prefix("ack ") {
                last = n.parse().expect("ack number");
            }
        }
        assert!(last >= acknowledged, "acks go forward");
        acknowledged = last;

        let banks = open(&path);
        let seq = banks.seq();
        // The guarantee (docs/bank.md): every acknowledged update is in the file; of the
        // unacknowledged ones only the event in flight may be (its commit done, its `ack`
        // line not yet written), nothing beyond it, since the writer starts event N+1 only
        // after acknowledging N; and the file is a prefix of the writer's stream (the replay
        // below).
        assert!(
            seq == acknowledged || seq == acknowledged + 1,
            "round {round}: file holds {seq} events, {acknowledged} were acknowledged (expected {acknowledged}, or one more in flight)"
        );
        in_flight_seen += usize::from(seq > acknowledged);
        acknowledged = seq;
        let mut reference = Banks::in_memory(SHAPE, gram(), DEFAULT_THRESHOLD).expect("ref");
        for n in 1..=seq {
            let (polarity, r) = event(n);
            reference.insert(polarity, &r).expect("reference insert");
        }
        for layer in 0..SHAPE.layers {
            for polarity in [Polarity::Plus, Polarity::Minus] {
                let got: Vec<&[u8]> = banks.entries(layer, polarity).collect();
                let want: Vec<&[u8]> = reference.entries(layer, polarity).collect();
                assert_eq!(got, want, "round {round}, layer {layer}, {polarity:?}");
            }
        }
    }
    assert!(
        acknowledged > ROUNDS as u64,
        "the writer got too little done ({acknowledged} events) to test anything"
    );
    eprintln!(
        "{ROUNDS} kills, {acknowledged} events, {in_flight_seen} kills left an unacknowledged event committed"
    );
}
