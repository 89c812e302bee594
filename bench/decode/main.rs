//! Decoder benchmark on the real SmolLM2 GGUF and a PDDLGym minecraft test task:
//! 1. the per-step cost over the 49,152-token vocabulary of constraint masking (grammar,
//!    applicable), of the contrastive choice (Eq. 11-13) and of plain argmax;
//! 2. the per-plan latency of contrastive planning (two branches as one batch, sharing
//!    the prompt's keys and values) against plain greedy decoding (one branch), for the
//!    same prompt and the same number of generated tokens (no stop token).
//!
//! Usage: cargo bench --bench decode -- [--tokens N] [--repeat N] [--threads N]

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use nesypr::decode::run::share_prompt;
use nesypr::decode::{Automaton, Constraint, Decoder, Mode, Rule, THETA, choose, p_cp};
use nesypr::model::generate::{Stop, argmax};
use nesypr::model::gguf::GgufFile;
use nesypr::model::llama::Model;
use nesypr::model::tokenizer::Tokenizer;
use nesypr::pddl::{Domain, GroundTask, Problem};

const PROBLEM: &str = "pddlgym/minecraft_test/test_problem0.pddl";

fn stats(mut v: Vec<Duration>) -> (f64, f64) {
    v.sort();
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    (us(v[0]), us(v[v.len() / 2]))
}

/// Times `f` `n` times: (min, median) in µs.
fn time(n: usize, mut f: impl FnMut()) -> (f64, f64) {
    let v = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    stats(v)
}

fn main() -> Result<()> {
    let (mut tokens, mut repeat, mut threads) = (40usize, 3usize, 2usize);
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || -> Result<usize> {
            it.next()
                .with_context(|| format!("{flag} needs a value"))?
                .parse()
                .with_context(|| format!("{flag} needs a number"))
        };
        match flag.as_str() {
            "--tokens" => tokens = value()?,
            "--repeat" => repeat = value()?,
            "--threads" => threads = value()?,
            "--bench" => {}
            _ => bail!("unknown flag {flag} (--tokens N, --repeat N, --threads N)"),
        }
    }
    let dir = nesypr::assets::dir();
    let g = GgufFile::open(&nesypr::assets::default_gguf())?;
    let tok = Tokenizer::from_gguf(&g)?;
    let model = Model::load(&g, threads)?;
    let d = Domain::from_file(&dir.join("pddlgym/minecraft.pddl"))?;
    let p = Problem::from_file(&dir.join(PROBLEM), &d)?;
    let task = GroundTask::new(&d, &p)?;
    let end = tok.token_id("<|im_end|>").context("no <|im_end|> token")?;
    let built = Instant::now();
    let a = Automaton::new(&task, &tok, end)?;
    let build_ms = built.elapsed().as_secs_f64() * 1e3;
    let vocab = tok.vocab_size();
    println!(
        "task {PROBLEM}: {} lines, {} trie nodes, built in {build_ms:.1} ms; vocab {vocab}",
        a.lines(),
        a.nodes()
    );

    // 1. Per-step costs on logits of the real model's first plan step.
    let text = std::fs::read_to_string(dir.join(PROBLEM))?;
    let prompt = tok.encode(&format!(
        "<|im_start|>user\nWrite a plan, one action per line.\n{text}<|im_end|>\n<|im_start|>assistant\n"
    ))?;
    let mut scratch = model.scratch(64, 2);
    let _ = share_prompt(&model, &mut scratch, &prompt, 2, 4, &mut ())?;
    let logits = scratch.logits()[..2 * vocab].to_vec();
    let (plus, minus) = logits.split_at(vocab);
    let n = 2000;
    let mut row = plus.to_vec();
    println!("| step operation (vocab {vocab}) | min µs | median µs |");
    println!("| --- | --- | --- |");
    for mode in [Mode::Grammar, Mode::Applicable] {
        let mut c = Constraint::new(&a, &task, mode);
        let (mn, md) = time(n, || {
            row.copy_from_slice(plus);
            c.mask(&mut row);
        });
        println!(
            "| copy + mask, {mode:?}, line start ({} allowed) | {mn:.1} | {md:.1} |",
            c.allowed().len()
        );
    }
    let (mn, md) = time(n, || {
        std::hint::black_box(argmax(plus));
    });
    println!("| argmax (greedy) | {mn:.1} | {md:.1} |");
    let (mn, md) = time(n, || {
        std::hint::black_box(choose(plus, minus, THETA).ok());
    });
    println!("| contrastive choice (`choose`) | {mn:.1} | {md:.1} |");
    let mut out = vec![0.0; vocab];
    let (mn, md) = time(n / 4, || {
        p_cp(plus, minus, THETA, &mut out).ok();
    });
    println!("| full p_CP distribution (`p_cp`, tests only) | {mn:.1} | {md:.1} |");
    let mut dec = Decoder::new(Rule::Contrastive { theta: THETA }, vocab, tokens);
    let mut c = Constraint::new(&a, &task, Mode::Grammar);
    let (mn, md) = time(n, || {
        std::hint::black_box(dec.choose(&logits, Some(&mut c)).ok());
    });
    println!(
        "| Decoder::choose, contrastive + grammar (copy, 2 masks, choose) | {mn:.1} | {md:.1} |"
    );

    // 2. Per-plan latency, prefill excluded, same number of tokens.
    let stop = Stop {
        max_tokens: tokens,
        tokens: vec![],
    };
    println!();
    println!(
        "| plan decoding ({tokens} tokens, threads {threads}) | min ms | median ms | tokens out | forced | forwards |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    let mut base = 0.0;
    for (label, rule, mode) in [
        ("greedy, 1 branch, none", Rule::Greedy, Mode::None),
        (
            "contrastive, 2 branches, none",
            Rule::Contrastive { theta: THETA },
            Mode::None,
        ),
        ("greedy, 1 branch, grammar", Rule::Greedy, Mode::Grammar),
        (
            "contrastive, 2 branches, grammar",
            Rule::Contrastive { theta: THETA },
            Mode::Grammar,
        ),
    ] {
        let mut times = vec![];
        let mut last = None;
        for _ in 0..repeat {
            let mut caches = share_prompt(
                &model,
                &mut scratch,
                &prompt,
                rule.branches(),
                tokens + 1,
                &mut (),
            )?;
            let mut refs: Vec<_> = caches.iter_mut().collect();
            let mut c = (mode != Mode::None).then(|| Constraint::new(&a, &task, mode));
            let mut dec = Decoder::new(rule, vocab, tokens);
            let t = Instant::now();
            let r = dec.run(
                &model,
                &mut scratch,
                &mut refs,
                &mut (),
                c.as_mut(),
                &stop,
                &[],
            )?;
            times.push(t.elapsed());
            last = Some(r);
        }
        let (mn, md) = stats(times);
        let (mn, md) = (mn / 1e3, md / 1e3);
        if base == 0.0 {
            base = md;
        }
        let r = last.context("--repeat must be at least 1")?;
        println!(
            "| {label} | {mn:.1} | {md:.1} ({:.2}× greedy none) | {} | {} | {} |",
            md / base,
            r.tokens.len(),
            r.forced,
            r.forwards
        );
    }
    Ok(())
}
