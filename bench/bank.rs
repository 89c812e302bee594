//! Bank benchmarks (`cargo bench --bench bank`): reconstruction time of R+ and R- against
//! bank capacity, on a SmolLM2-like shape (K=256, d=32, q=18, S=8, L_mem 2 and 4), and
//! the cost of one feedback event in memory and in a bank file. Prints a Markdown table;
//! results are recorded in bench/results/bank.md.

use std::hint::black_box;
use std::time::{Duration, Instant};

use nesypr::bank::{Banks, DEFAULT_THRESHOLD, Gram, Outcome, Polarity, Reconstruction, Shape};

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn shape(layers: usize, capacity: usize) -> Shape {
    Shape {
        units: 256,
        unit_dim: 32,
        chunks: 18,
        slots: 8,
        layers,
        capacity_plus: capacity,
        capacity_minus: capacity,
    }
}

fn gram(shape: &Shape) -> Gram {
    let book: Vec<f32> = (0..shape.units * shape.unit_dim)
        .map(|i| (mix(i as u64) % 20001) as f32 / 10000.0 - 1.0)
        .collect();
    Gram::from_book(&book, shape.units, shape.unit_dim).expect("book")
}

fn procedure(shape: &Shape, seed: u64) -> Vec<u8> {
    (0..shape.procedure_len() as u64)
        .map(|i| (mix(seed.wrapping_mul(7919).wrapping_add(i)) % shape.units as u64) as u8)
        .collect()
}

/// Banks with both polarities of every layer filled to `fill` entries.
fn filled(shape: Shape, fill: usize) -> Banks {
    let mut banks = Banks::in_memory(shape, gram(&shape), DEFAULT_THRESHOLD).expect("banks");
    let per_event = shape.slots;
    for e in 0..fill.div_ceil(per_event) as u64 {
        for polarity in [Polarity::Plus, Polarity::Minus] {
            banks
                .insert(polarity, &procedure(&shape, e * 2 + polarity as u64))
                .expect("insert");
        }
    }
    banks
}

/// Minimum, median and 99th percentile of `f`'s time over repeated calls filling about
/// `budget`. On a shared machine the minimum is the closest to the uncontended cost.
fn time(budget: Duration, mut f: impl FnMut()) -> (Duration, Duration, Duration, usize) {
    let mut samples = Vec::with_capacity(1 << 16);
    let start = Instant::now();
    while start.elapsed() < budget || samples.len() < 20 {
        let t = Instant::now();
        f();
        samples.push(t.elapsed());
    }
    samples.sort();
    let n = samples.len();
    (
        samples[0],
        samples[n / 2],
        samples[(n * 99 / 100).min(n - 1)],
        n,
    )
}

fn us(d: Duration) -> String {
    format!("{:.1}", d.as_secs_f64() * 1e6)
}

fn main() {
    let budget = Duration::from_millis(400);
    println!(
        "## Reconstruction of R+ and R- (K=256, d=32, q=18, S=8; both banks of every layer full)\n"
    );
    println!(
        "| L_mem | entries per bank | entries scanned | min µs | median µs | p99 µs | calls |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for layers in [2, 4] {
        for capacity in [16, 32, 64, 128, 256, 1024, 4096] {
            let shape = shape(layers, capacity);
            let mut banks = filled(shape, capacity);
            let r = procedure(&shape, 999_999);
            let mut out = Reconstruction::new(&shape);
            let (min, median, p99, n) = time(budget, || {
                banks
                    .reconstruct(black_box(&r), &mut out)
                    .expect("reconstruct");
                black_box(&out);
            });
            let scanned = layers * 2 * banks.len(0, Polarity::Plus);
            println!(
                "| {layers} | {capacity} | {scanned} | {} | {} | {} | {n} |",
                us(min),
                us(median),
                us(p99)
            );
        }
    }

    println!(
        "\n## One feedback event (L_mem=4, S=8: 32 composite procedures; banks full at 4096)\n"
    );
    println!("| where | min µs | median µs | p99 µs | calls |");
    println!("| --- | --- | --- | --- | --- |");
    let shape = shape(4, 4096);
    let mut banks = filled(shape, 4096);
    let mut out = Reconstruction::new(&shape);
    let mut seed = 10_000_000u64;
    let (min, median, p99, n) = time(budget, || {
        seed += 1;
        banks
            .reconstruct(&procedure(&shape, seed), &mut out)
            .expect("reconstruct");
        banks.feedback(Outcome::Success, &out).expect("feedback");
    });
    println!(
        "| in memory (reconstruct + feedback) | {} | {} | {} | {n} |",
        us(min),
        us(median),
        us(p99)
    );

    let dir = std::env::temp_dir().join(format!("nesypr-bank-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("banks");
    let _ = std::fs::remove_file(&path);
    let mut banks =
        Banks::open(&path, &[1; 32], shape, gram(&shape), DEFAULT_THRESHOLD).expect("bank file");
    let (min, median, p99, n) = time(budget, || {
        seed += 1;
        banks
            .reconstruct(&procedure(&shape, seed), &mut out)
            .expect("reconstruct");
        banks.feedback(Outcome::Success, &out).expect("feedback");
    });
    println!(
        "| bank file on {} (reconstruct + feedback, msync) | {} | {} | {} | {n} |",
        dir.display(),
        us(min),
        us(median),
        us(p99)
    );
    drop(banks);
    let g = gram(&shape);
    let t = Instant::now();
    let banks = Banks::open(&path, &[1; 32], shape, g, DEFAULT_THRESHOLD).expect("reopen");
    println!(
        "\nReopening that file ({} bytes, {} events): {} µs",
        std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0),
        banks.seq(),
        us(t.elapsed())
    );
    drop(banks);
    let _ = std::fs::remove_dir_all(&dir);
}
