//! The backbone on the real SmolLM2 Q4_1 GGUF: a shared prefix gives the same tokens as
//! recomputing it, each row of a batch of two equals its single run, chunked prefill equals
//! token-by-token prefill, the SIMD kernels agree with the scalar ones, and bad input gives
//! an error.

use std::sync::Arc;

use nesypr::model::generate::{Stop, StopReason, argmax, generate, prefill};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::{KvCache, PrefixCache};
use nesypr::model::llama::{Model, ModelError, Row};
use nesypr::model::quant::Kernels;
use nesypr::model::tokenizer::Tokenizer;

fn load() -> (GgufFile, Model, Tokenizer) {
    let g =
        GgufFile::open(&nesypr::assets::default_gguf()).expect("default GGUF (run tools/setup)");
    let m = Model::load(&g, 2).expect("load model");
    let t = Tokenizer::from_gguf(&g).expect("tokenizer");
    (g, m, t)
}

/// A domain-knowledge prefix and a task that continues it, as the planner builds them.
fn prompt(t: &Tokenizer) -> (Vec<u32>, Vec<u32>) {
    let dir = nesypr::assets::dir().join("pddlgym");
    let domain = std::fs::read_to_string(dir.join("minecraft.pddl")).expect("domain");
    let problem = std::fs::read_to_string(dir.join("minecraft/problem0.pddl")).expect("problem");
    let prefix = t
        .encode(&format!("<|im_start|>system\n{}", &domain[..600]))
        .unwrap();
    let task = t
        .encode(&format!(
            "\n{}<|im_end|>\n<|im_start|>assistant\n",
            &problem[..400]
        ))
        .unwrap();
    (prefix, task)
}

fn stop(t: &Tokenizer) -> Stop {
    Stop {
        max_tokens: 12,
        tokens: t.control_tokens().to_vec(),
    }
}

#[test]
fn cached_prefix_gives_the_same_tokens_and_logits() {
    let (_g, m, t) = load();
    let (prefix, task) = prompt(&t);
    let whole: Vec<u32> = prefix.iter().chain(&task).copied().collect();
    let mut scratch = m.scratch(64, 2);

    let mut plain = KvCache::new(m.config(), 512);
    let a = generate(
        &m,
        &mut scratch,
        &mut plain,
        &whole,
        &stop(&t),
        &mut (),
        &mut |_, _| {},
    )
    .unwrap();

    // The domain prefix once, frozen, stored, found again and shared by two requests.
    let mut builder = KvCache::new(m.config(), prefix.len());
    prefill(&m, &mut scratch, &mut builder, &prefix, &mut ()).unwrap();
    let mut store = PrefixCache::new(4);
    store.insert(builder.freeze());
    for _ in 0..2 {
        let shared = store.longest(&whole).expect("prefix found");
        assert_eq!(shared.len(), prefix.len());
        let mut cache = KvCache::with_prefix(m.config(), shared, 256);
        let rest = &whole[cache.len()..];
        let b = generate(
            &m,
            &mut scratch,
            &mut cache,
            rest,
            &stop(&t),
            &mut (),
            &mut |_, _| {},
        )
        .unwrap();
        assert_eq!(a, b);
        assert_eq!(cache.tokens()[..whole.len()], whole[..]);
    }
    assert!(!a.tokens.is_empty());
}

#[test]
fn each_row_of_a_batch_of_two_equals_its_single_run() {
    let (_g, m, t) = load();
    let (prefix, task) = prompt(&t);
    let prompt: Vec<u32> = prefix.iter().chain(&task).copied().collect();
    let mut scratch = m.scratch(64, 2);
    let mut base = KvCache::new(m.config(), prompt.len());
    prefill(&m, &mut scratch, &mut base, &prompt, &mut ()).unwrap();
    let shared: Arc<_> = base.freeze();
    let first = argmax(scratch.logits()).unwrap();

    // Two continuations that differ (as the R+ and R- branches do), stepped together.
    let starts = [first, t.encode(" (").unwrap()[0]];
    let steps = 6;
    let mut batch_logits = vec![Vec::new(); 2];
    {
        let mut c0 = KvCache::with_prefix(m.config(), shared.clone(), steps);
        let mut c1 = KvCache::with_prefix(m.config(), shared.clone(), steps);
        let mut next = starts;
        for _ in 0..steps {
            let rows = [
                Row {
                    seq: 0,
                    token: next[0],
                },
                Row {
                    seq: 1,
                    token: next[1],
                },
            ];
            m.forward(&mut scratch, &rows, &mut [&mut c0, &mut c1], &mut (), true)
                .unwrap();
            let v = m.config().vocab;
            for (s, n) in next.iter_mut().enumerate() {
                let l = &scratch.logits()[s * v..(s + 1) * v];
                batch_logits[s].extend_from_slice(l);
                *n = argmax(l).unwrap();
            }
        }
    }
    for (s, &start) in starts.iter().enumerate() {
        let mut c = KvCache::with_prefix(m.config(), shared.clone(), steps);
        let mut next = start;
        let mut single = Vec::new();
        for _ in 0..steps {
            m.forward(
                &mut scratch,
                &[Row {
                    seq: 0,
                    token: next,
                }],
                &mut [&mut c],
                &mut (),
                true,
            )
            .unwrap();
            single.extend_from_slice(scratch.logits());
            next = argmax(scratch.logits()).unwrap();
        }
        assert_eq!(single, batch_logits[s], "row {s}");
    }
}

#[test]
fn chunked_prefill_equals_token_by_token() {
    let (_g, m, t) = load();
    let (prefix, _) = prompt(&t);
    let mut big = m.scratch(64, 1);
    let mut c1 = KvCache::new(m.config(), prefix.len());
    prefill(&m, &mut big, &mut c1, &prefix, &mut ()).unwrap();
    let mut one = m.scratch(1, 1);
    let mut c2 = KvCache::new(m.config(), prefix.len());
    prefill(&m, &mut one, &mut c2, &prefix, &mut ()).unwrap();
    assert_eq!(big.logits(), one.logits());
}

/// The whole forward with the scalar kernels: same greedy token, logits within 5% of the
/// logit range. The kernels differ only in the order of float sums (1e-5, see the unit
/// tests), but a difference that flips the rounding of an 8-bit activation grows through
/// 30 blocks: measured 0.65 on a range of 27.8 for this prompt.
#[test]
fn simd_forward_agrees_with_scalar_forward() {
    let (g, m, t) = load();
    let reference = Model::load_with(&g, 2, Kernels::scalar()).unwrap();
    let ids = t
        .encode("(define (problem craft) (:domain minecraft)")
        .unwrap();
    let mut s1 = m.scratch(32, 1);
    let mut s2 = reference.scratch(32, 1);
    let mut c1 = KvCache::new(m.config(), 64);
    let mut c2 = KvCache::new(m.config(), 64);
    prefill(&m, &mut s1, &mut c1, &ids, &mut ()).unwrap();
    prefill(&reference, &mut s2, &mut c2, &ids, &mut ()).unwrap();
    let (a, b) = (s1.logits(), s2.logits());
    assert!(a.iter().chain(b).all(|v| v.is_finite()));
    let range =
        b.iter().fold(f32::MIN, |x, &y| x.max(y)) - b.iter().fold(f32::MAX, |x, &y| x.min(y));
    let diff = a.iter().zip(b).fold(0f32, |x, (p, q)| x.max((p - q).abs()));
    assert!(diff <= 0.05 * range, "max diff {diff}, range {range}");
    assert_eq!(argmax(a), argmax(b));
}

#[test]
fn hook_sees_every_block_and_logits_hook_steers() {
    struct Count(Vec<usize>);
    impl nesypr::model::llama::BlockHook for Count {
        fn after_block(
            &mut self,
            layer: usize,
            rows: &[nesypr::model::llama::RowInfo],
            hidden: &mut [f32],
        ) {
            assert_eq!(hidden.len(), rows.len() * 576);
            self.0.push(layer);
        }
    }
    let (_g, m, t) = load();
    let ids = t.encode("Hello").unwrap();
    let mut s = m.scratch(8, 1);
    let mut c = KvCache::new(m.config(), 16);
    let mut hook = Count(Vec::new());
    let forced = t.encode(" world").unwrap()[0];
    let stop = Stop {
        max_tokens: 3,
        tokens: vec![],
    };
    let out = generate(&m, &mut s, &mut c, &ids, &stop, &mut hook, &mut |_, l| {
        l.iter_mut().for_each(|x| *x = f32::NEG_INFINITY);
        l[forced as usize] = 0.0;
    })
    .unwrap();
    assert_eq!(out.tokens, vec![forced; 3]);
    assert_eq!(out.stop, StopReason::MaxTokens);
    // Prefill and two decode steps, 30 blocks each.
    assert_eq!(hook.0.len(), 3 * 30);
    assert_eq!(hook.0[..30], (0..30).collect::<Vec<_>>()[..]);
}

#[test]
fn bad_input_is_an_error() {
    let (_g, m, _t) = load();
    let mut s = m.scratch(4, 1);
    let mut c = KvCache::new(m.config(), 2);
    let bad = m.forward(
        &mut s,
        &[Row {
            seq: 0,
            token: 49152,
        }],
        &mut [&mut c],
        &mut (),
        true,
    );
    assert!(matches!(bad, Err(ModelError::Token { token: 49152, .. })));
    assert_eq!(c.len(), 0);
    let full = prefill(&m, &mut s, &mut c, &[1, 2, 3], &mut ());
    assert!(matches!(
        full,
        Err(ModelError::CacheFull {
            need: 3,
            left: 2,
            ..
        })
    ));
    let wide = m.forward(
        &mut s,
        &[Row { seq: 0, token: 1 }; 5],
        &mut [&mut c],
        &mut (),
        true,
    );
    assert!(matches!(
        wide,
        Err(ModelError::BatchTooLarge { rows: 5, .. })
    ));
    let orphan = m.forward(
        &mut s,
        &[Row { seq: 1, token: 1 }],
        &mut [&mut c],
        &mut (),
        true,
    );
    assert!(matches!(orphan, Err(ModelError::Batch(_))));
    let mut tiny = KvCache::new(m.config(), 1);
    let out = generate(
        &m,
        &mut s,
        &mut tiny,
        &[1],
        &Stop {
            max_tokens: 5,
            tokens: vec![],
        },
        &mut (),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(out.stop, StopReason::CacheFull);
}
