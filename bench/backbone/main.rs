//! Backbone benchmark: prefill and decode tokens/s and peak RSS of `nesypr`'s decoder on a
//! GGUF, for one prompt, thread count and number of greedy tokens. Prints one JSON line.
//! `bench/backbone/run` runs it beside llama.cpp on the same file, prompt and threads, and
//! records both under bench/results/.
//!
//! With `--step-rows 1,2,4` it instead times one decode step of R sequences (one token
//! each, every sequence continuing the prompt as a shared prefix: the contrastive branches'
//! shape) and prints one JSON line per R.
//!
//! Usage: cargo bench --bench backbone -- [--model GGUF] [--prompt-file F] [--threads N]
//!        [--tokens N] [--repeat N] [--step-rows R,R,...]
//!        [--kernels Avx2|Avx512Vnni|Avx512Vnni-rows|Scalar] (`-rows`: without the tiled path)

use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use nesypr::model::generate::{Stop, prefill, timed_generate};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::KvCache;
use nesypr::model::llama::{Model, Row};
use nesypr::model::quant::Kernels;
use nesypr::model::tokenizer::Tokenizer;

struct Args {
    model: std::path::PathBuf,
    prompt_file: std::path::PathBuf,
    threads: usize,
    tokens: usize,
    repeat: usize,
    step_rows: Vec<usize>,
    /// Kernel set by name (`Kernels::available()`'s `Isa`, e.g. `Avx2`); the fastest if
    /// unset.
    kernels: Option<String>,
}

fn args() -> Result<Args> {
    let mut a = Args {
        model: nesypr::assets::default_gguf(),
        prompt_file: std::path::PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/bench/backbone/prompt.txt"
        )),
        threads: 2,
        tokens: 40,
        repeat: 3,
        step_rows: Vec::new(),
        kernels: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--model" => a.model = value()?.into(),
            "--prompt-file" => a.prompt_file = value()?.into(),
            "--threads" => a.threads = value()?.parse()?,
            "--tokens" => a.tokens = value()?.parse()?,
            "--repeat" => a.repeat = value()?.parse()?,
            "--step-rows" => {
                a.step_rows = value()?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?
            }
            "--kernels" => a.kernels = Some(value()?),
            "--bench" => {}
            other => bail!("unknown argument {other}"),
        }
    }
    Ok(a)
}

/// Peak resident set of this process in bytes (Linux `VmHWM`).
fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// CPU time of this process (all threads) in seconds, from `/proc/self/stat` (clock ticks
/// of 10 ms): on a shared machine it measures the work of a step where wall time also
/// counts the time other processes held the cores.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat
        .get(stat.rfind(')')? + 2..)?
        .split_whitespace()
        .collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

/// Times one decode step of `rows` sequences that share the prompt's KV as a prefix, each
/// feeding one token per step for `a.tokens` steps; prints the best and median step.
fn step(a: &Args, model: &Model, ids: &[u32], rows: usize) -> Result<()> {
    let mut scratch = model.scratch(128, rows);
    let mut first = KvCache::new(model.config(), ids.len());
    prefill(model, &mut scratch, &mut first, ids, &mut ())?;
    let shared = first.freeze();
    let mut caches: Vec<KvCache> = (0..rows)
        .map(|_| KvCache::with_prefix(model.config(), Arc::clone(&shared), a.tokens))
        .collect();
    let batch: Vec<Row> = (0..rows)
        .map(|seq| Row {
            seq,
            token: 30 + seq as u32,
        })
        .collect();
    let mut times = Vec::with_capacity(a.repeat.max(1) * a.tokens);
    let cpu0 = cpu_seconds().unwrap_or(0.0);
    for _ in 0..a.repeat.max(1) {
        let mut refs: Vec<&mut KvCache> = caches.iter_mut().collect();
        refs.iter_mut().for_each(|c| c.clear());
        for _ in 0..a.tokens {
            let t = Instant::now();
            model.forward(&mut scratch, &batch, &mut refs, &mut (), true)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let cpu_ms = (cpu_seconds().unwrap_or(0.0) - cpu0) * 1e3 / times.len() as f64;
    times.sort_by(f64::total_cmp);
    println!(
        "{{\"engine\":\"nesypr\",\"kernels\":\"{:?}\",\"tiled\":{},\"threads\":{},\"step_rows\":{rows},\"prefix_tokens\":{},\"steps\":{},\"best_ms\":{:.2},\"median_ms\":{:.2},\"cpu_ms\":{cpu_ms:.2}}}",
        model.kernels().isa(),
        model.kernels().tiled(),
        a.threads,
        ids.len(),
        times.len(),
        times[0],
        times[times.len() / 2],
    );
    Ok(())
}

fn main() -> Result<()> {
    let a = args()?;
    let text = std::fs::read_to_string(&a.prompt_file)
        .with_context(|| format!("reading {}", a.prompt_file.display()))?;
    let gguf = GgufFile::open(&a.model)?;
    let tokenizer = Tokenizer::from_gguf(&gguf)?;
    let kernels = match &a.kernels {
        None => Kernels::detect(),
        Some(name) => {
            // `NAME-rows`: the kernel set without its tiled path (prefill on row kernels).
            let (isa, rows_only) = match name.strip_suffix("-rows") {
                Some(isa) => (isa, true),
                None => (name.as_str(), false),
            };
            let k = Kernels::available()
                .into_iter()
                .find(|k| format!("{:?}", k.isa()) == isa)
                .with_context(|| format!("kernels {isa} do not run on this CPU"))?;
            if rows_only { k.without_tiles() } else { k }
        }
    };
    let model = Model::load_with(&gguf, a.threads, kernels)?;
    let ids = tokenizer.encode(&text)?;
    if !a.step_rows.is_empty() {
        if a.tokens == 0 {
            bail!("--tokens must be at least 1");
        }
        for &rows in &a.step_rows {
            step(&a, &model, &ids, rows)?;
        }
        return Ok(());
    }
    let mut scratch = model.scratch(128, 1);
    let mut cache = KvCache::new(model.config(), ids.len() + a.tokens);
    let stop = Stop {
        max_tokens: a.tokens,
        tokens: Vec::new(),
    };
    let (mut best_prefill, mut best_decode) = (f64::MAX, f64::MAX);
    let mut out = Vec::new();
    for _ in 0..a.repeat.max(1) {
        cache.clear();
        let t0 = Instant::now();
        prefill(&model, &mut scratch, &mut cache, &ids, &mut ())?;
        best_prefill = best_prefill.min(t0.elapsed().as_secs_f64());
        cache.clear();
        // Decode time: generation minus its own prefill (measured inside the same call).
        let (g, _, decode) = timed_generate(&model, &mut scratch, &mut cache, &ids, &stop)?;
        // n tokens need n - 1 decode steps after the prefill gave the first.
        best_decode = best_decode.min(decode.as_secs_f64() / (g.tokens.len().max(2) - 1) as f64);
        out = g.tokens;
    }
    println!(
        "{{\"engine\":\"nesypr\",\"kernels\":\"{:?}\",\"tiled\":{},\"threads\":{},\"prompt_tokens\":{},\"generated\":{},\"prefill_tok_s\":{:.1},\"decode_tok_s\":{:.1},\"peak_rss_mb\":{:.1},\"gguf_mb\":{:.1},\"text\":{:?}}}",
        model.kernels().isa(),
        model.kernels().tiled(),
        a.threads,
        ids.len(),
        out.len(),
        ids.len() as f64 / best_prefill,
        1.0 / best_decode,
        peak_rss().unwrap_or(0) as f64 / 1e6,
        gguf.mmap().len() as f64 / 1e6,
        tokenizer.decode(&out)?,
    );
    Ok(())
}
