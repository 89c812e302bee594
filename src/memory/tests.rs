//! Tests of the memory module on a tiny random llama GGUF written here: identity at
//! initialization, the inference hook against the training graph, and the graph's
//! gradients against finite differences.

use std::collections::HashMap;

use candle_core::quantized::gguf_file::{self, Value};
use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::{DType, Device, Tensor};

use super::graph::{self, FrozenTop, MemoryVars, Vq};
use super::weights::{Rng, init};
use super::{AdapterHook, MemoryConfig, MemoryHook, MemoryWeights, NamedTensors};
use crate::model::generate::prefill;
use crate::model::gguf::GgufFile;
use crate::model::kv_cache::KvCache;
use crate::model::llama::{Model, Row};

pub(crate) const VOCAB: usize = 64;
const D: usize = 32;
const LAYERS: usize = 3;

/// [`tiny_gguf`] written to a temporary folder and opened; the folder lives as long as the
/// returned guard.
pub(crate) fn tiny_file(seed: u64) -> (tempfile::TempDir, GgufFile) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.gguf");
    tiny_gguf(&path, seed);
    let g = GgufFile::open(&path).unwrap();
    (dir, g)
}

/// Writes a tiny llama GGUF (Q8_0 matrices) to `path`; returns its weights dequantized.
pub(crate) fn tiny_gguf(path: &std::path::Path, seed: u64) -> HashMap<String, Tensor> {
    let (ffn, heads, kv_heads) = (64, 4, 2);
    let mut rng = Rng::new(seed);
    let mut q = Vec::new();
    let mut add = |name: String, shape: Vec<usize>, scale: f32, offset: f32| {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n)
            .map(|_| (rng.uniform() * 2.0 - 1.0) * scale + offset)
            .collect();
        let t = Tensor::from_vec(data, shape.as_slice(), &Device::Cpu).unwrap();
        let ty = if shape.len() == 1 {
            GgmlDType::F32
        } else {
            GgmlDType::Q8_0
        };
        q.push((name, QTensor::quantize(&t, ty).unwrap()));
    };
    add("token_embd.weight".into(), vec![VOCAB, D], 1.0, 0.0);
    add("output_norm.weight".into(), vec![D], 0.2, 1.0);
    for i in 0..LAYERS {
        let n = |s: &str| format!("blk.{i}.{s}");
        add(n("attn_norm.weight"), vec![D], 0.2, 1.0);
        add(n("attn_q.weight"), vec![D, D], 0.3, 0.0);
        add(n("attn_k.weight"), vec![kv_heads * D / heads, D], 0.3, 0.0);
        add(n("attn_v.weight"), vec![kv_heads * D / heads, D], 0.3, 0.0);
        add(n("attn_output.weight"), vec![D, D], 0.2, 0.0);
        add(n("ffn_norm.weight"), vec![D], 0.2, 1.0);
        add(n("ffn_gate.weight"), vec![ffn, D], 0.3, 0.0);
        add(n("ffn_up.weight"), vec![ffn, D], 0.3, 0.0);
        add(n("ffn_down.weight"), vec![D, ffn], 0.2, 0.0);
    }
    let tokens = Value::Array((0..VOCAB).map(|i| Value::String(format!("t{i}"))).collect());
    let meta: Vec<(&str, Value)> = vec![
        ("general.architecture", Value::String("llama".into())),
        ("llama.block_count", Value::U32(LAYERS as u32)),
        ("llama.embedding_length", Value::U32(D as u32)),
        ("llama.feed_forward_length", Value::U32(ffn as u32)),
        ("llama.attention.head_count", Value::U32(heads as u32)),
        ("llama.attention.head_count_kv", Value::U32(kv_heads as u32)),
        ("llama.rope.freq_base", Value::F32(10_000.0)),
        ("llama.attention.layer_norm_rms_epsilon", Value::F32(1e-5)),
        ("llama.context_length", Value::U32(256)),
        ("tokenizer.ggml.tokens", tokens),
    ];
    let meta: Vec<(&str, &Value)> = meta.iter().map(|(k, v)| (*k, v)).collect();
    let tensors: Vec<(&str, &QTensor)> = q.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let mut f = std::fs::File::create(path).unwrap();
    gguf_file::write(&mut f, &meta, &tensors).unwrap();
    q.iter()
        .map(|(n, t)| (n.clone(), t.dequantize(&Device::Cpu).unwrap()))
        .collect()
}

pub(crate) fn tiny_cfg() -> MemoryConfig {
    MemoryConfig {
        layers: vec![1, 2],
        hidden: D,
        slots: 4,
        units: 16,
        unit_dim: 8,
        key_dim: 8,
        kind: crate::memory::Kind::Memory,
        adapter_rank: 0,
    }
}

/// The tiny model's adapter at the same layers.
pub(crate) fn tiny_adapter_cfg() -> MemoryConfig {
    let c = tiny_cfg();
    MemoryConfig::adapter(c.layers, c.hidden, 12)
}

/// Init weights with the zero tensors (w_o, g_o, b_o, b_up) made random, so that the
/// memory changes the output.
pub(crate) fn live_weights(cfg: &MemoryConfig, seed: u64) -> NamedTensors {
    let mut rng = Rng::new(seed ^ 0xABCD);
    init(cfg, seed)
        .into_iter()
        .map(|(n, s, mut v)| {
            if v.iter().all(|&x| x == 0.0) {
                v.iter_mut().for_each(|x| *x = rng.normal() * 0.3);
            }
            (n, s, v)
        })
        .collect()
}

/// Logits of every plan row (from the marker on) with `hook`, feeding one row at a time;
/// the first `from` tokens are a prefix computed without the hook and shared.
fn plan_logits(
    model: &Model,
    tokens: &[u32],
    from: usize,
    prompt_len: usize,
    hook: &mut dyn crate::model::llama::BlockHook,
) -> Vec<Vec<f32>> {
    let mut scratch = model.scratch(16, 1);
    let mut cache = KvCache::new(model.config(), tokens.len());
    if from > 0 {
        prefill(model, &mut scratch, &mut cache, &tokens[..from], &mut ()).unwrap();
        cache = KvCache::with_prefix(model.config(), cache.freeze(), tokens.len());
    }
    prefill(
        model,
        &mut scratch,
        &mut cache,
        &tokens[from..prompt_len],
        hook,
    )
    .unwrap();
    let mut out = Vec::new();
    for &t in &tokens[prompt_len..tokens.len() - 1] {
        let row = [Row { seq: 0, token: t }];
        model
            .forward(&mut scratch, &row, &mut [&mut cache], hook, true)
            .unwrap();
        out.push(scratch.logits().to_vec());
    }
    out
}

fn example() -> (Vec<u32>, usize) {
    let tokens: Vec<u32> = (0..20u32).map(|i| (i * 37 + 5) % VOCAB as u32).collect();
    (tokens, 13)
}

#[test]
fn identity_at_initialization() {
    let (_dir, g) = tiny_file(3);
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_cfg();
    cfg.check(model.config().layers).unwrap();
    let w = MemoryWeights::from_tensors(cfg.clone(), &init(&cfg, 11)).unwrap();
    let (tokens, w_len) = example();
    let base = plan_logits(&model, &tokens, 0, w_len, &mut ());
    let mut hook = MemoryHook::new(&w, 1, 32);
    hook.begin(0, w_len).unwrap();
    let with = plan_logits(&model, &tokens, 0, w_len, &mut hook);
    hook.check().unwrap();
    assert_eq!(base, with);
    // And live weights do change them.
    let live = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 11)).unwrap();
    let mut hook = MemoryHook::new(&live, 1, 32);
    hook.begin(0, w_len).unwrap();
    assert_ne!(base, plan_logits(&model, &tokens, 0, w_len, &mut hook));
}

#[test]
fn hook_matches_the_training_graph() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.gguf");
    let t = tiny_gguf(&path, 5);
    let g = GgufFile::open(&path).unwrap();
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_cfg();
    let w = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 21)).unwrap();
    // The graph gets the values the f16 bundle holds.
    let tensors = w.tensors();
    let (tokens, w_len) = example();
    let mut hook = MemoryHook::new(&w, 1, 32);
    hook.begin(0, w_len).unwrap();
    let got = plan_logits(&model, &tokens, 0, w_len, &mut hook);
    let base = plan_logits(&model, &tokens, 0, w_len, &mut ());

    let mut scratch = model.scratch(16, 1);
    let f = graph::extract(&model, &mut scratch, &cfg, None, &tokens, w_len).unwrap();
    let cpu = &Device::Cpu;
    let top =
        FrozenTop::from_tensors(model.config(), cfg.layers[0] + 1, &t, DType::F32, cpu).unwrap();
    let vars = MemoryVars::new(cfg.clone(), &tensors, DType::F32, cpu).unwrap();
    let batch = graph::Batch::from_features(&top, &[&f]).unwrap();
    let (losses, logits) = graph::forward(&top, &vars, &batch, Vq::StraightThrough).unwrap();
    let want: Vec<Vec<f32>> = logits.squeeze(0).unwrap().to_vec2().unwrap();
    // Same codes in both paths.
    let per_layer = cfg.slots * cfg.chunks();
    assert_eq!(
        losses.written[1].codes,
        &hook.codes()[per_layer..2 * per_layer]
    );
    // The backbone quantizes activations to 8 bits; the graph runs in f32. The memory's
    // effect (with − base) must agree far beyond that noise.
    let (mut err, mut effect) = (0f32, 0f32);
    for ((a, b), z) in got.iter().zip(&want).zip(&base) {
        for ((x, y), z) in a.iter().zip(b).zip(z) {
            err = err.max((x - y).abs());
            effect = effect.max((x - z).abs());
        }
    }
    assert!(effect > 0.5, "memory effect {effect}");
    assert!(
        err < 0.05 * effect,
        "graph vs hook: {err} (effect {effect})"
    );
}

/// The first plan logits of two sequences over one prompt, as one batch, after the hook
/// wrote memory from the prompt and `set` gave the sequences their procedures.
fn two_branch_logits(
    model: &Model,
    hook: &mut MemoryHook<&MemoryWeights>,
    tokens: &[u32],
    w_len: usize,
    set: &mut dyn FnMut(&mut MemoryHook<&MemoryWeights>),
) -> (Vec<f32>, Vec<f32>) {
    let mut scratch = model.scratch(16, 2);
    let mut cache = KvCache::new(model.config(), w_len);
    hook.begin(0, w_len).unwrap();
    prefill(model, &mut scratch, &mut cache, &tokens[..w_len], hook).unwrap();
    hook.write().unwrap();
    set(hook);
    let shared = cache.freeze();
    let mut a = KvCache::with_prefix(model.config(), shared.clone(), 1);
    let mut b = KvCache::with_prefix(model.config(), shared, 1);
    let marker = tokens[w_len];
    let rows = [
        Row {
            seq: 0,
            token: marker,
        },
        Row {
            seq: 1,
            token: marker,
        },
    ];
    model
        .forward(&mut scratch, &rows, &mut [&mut a, &mut b], hook, true)
        .unwrap();
    hook.check().unwrap();
    let (p, m) = scratch.logits().split_at(VOCAB);
    (p.to_vec(), m.to_vec())
}

#[test]
fn each_sequence_reads_its_own_procedure_over_one_working_memory() {
    let (_dir, g) = tiny_file(6);
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_cfg();
    let w = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 31)).unwrap();
    let (tokens, w_len) = example();
    // One sequence, memory written lazily at the marker: the reference.
    let mut hook = MemoryHook::new(&w, 1, 32);
    hook.begin(0, w_len).unwrap();
    let alone = plan_logits(&model, &tokens, 0, w_len, &mut hook);
    let composed = hook.codes().to_vec();
    let other: Vec<u8> = composed
        .iter()
        .map(|&k| ((k as usize + 1) % cfg.units) as u8)
        .collect();
    let mut hook = MemoryHook::new(&w, 2, 32);
    // Both read the composed R: both equal the single sequence.
    let (p, m) = two_branch_logits(&model, &mut hook, &tokens, w_len, &mut |_| {});
    assert_eq!(hook.codes(), composed.as_slice());
    assert_eq!(p, m);
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
    assert!(close(&p, &alone[0]));
    // Sequence 1 reads another R: its logits move, sequence 0's do not.
    let (p2, m2) = two_branch_logits(&model, &mut hook, &tokens, w_len, &mut |h| {
        h.set_procedure(1, &other).unwrap()
    });
    assert_eq!(p2, p);
    assert!(!close(&m2, &p), "sequence 1 ignored its procedure");
    // The same other R in both: equal again.
    let (p3, m3) = two_branch_logits(&model, &mut hook, &tokens, w_len, &mut |h| {
        h.set_procedure(0, &other).unwrap();
        h.set_procedure(1, &other).unwrap();
    });
    assert_eq!(p3, m3);
    assert_eq!(m3, m2);
    // Without the procedure-book both read M, whatever R they were given.
    hook.without_book(true);
    let (p4, m4) = two_branch_logits(&model, &mut hook, &tokens, w_len, &mut |h| {
        h.set_procedure(1, &other).unwrap()
    });
    assert_eq!(p4, m4);
    assert!(!close(&p4, &p));
    // Bad procedures are errors.
    assert!(hook.set_procedure(0, &other[1..]).is_err());
    let mut big = other.clone();
    big[0] = cfg.units as u8;
    assert!(hook.set_procedure(0, &big).is_err());
    assert!(hook.set_procedure(2, &other).is_err());
    hook.begin(0, w_len).unwrap();
    assert!(hook.write().is_err(), "no prompt rows seen yet");
}

#[test]
fn gradients_match_finite_differences() {
    check_gradients(&tiny_cfg());
}

#[test]
fn adapter_gradients_match_finite_differences() {
    check_gradients(&tiny_adapter_cfg());
}

/// The graph's gradients (f64, R held constant) of live weights of `cfg` against central
/// differences, at four random entries of every parameter.
fn check_gradients(cfg: &MemoryConfig) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.gguf");
    let t = tiny_gguf(&path, 8);
    let g = GgufFile::open(&path).unwrap();
    let model = Model::load(&g, 1).unwrap();
    let cfg = cfg.clone();
    let tensors = live_weights(&cfg, 4);
    let (tokens, w_len) = example();
    let mut scratch = model.scratch(16, 1);
    let f = graph::extract(&model, &mut scratch, &cfg, None, &tokens, w_len).unwrap();
    let cpu = &Device::Cpu;
    let top =
        FrozenTop::from_tensors(model.config(), cfg.layers[0] + 1, &t, DType::F64, cpu).unwrap();
    let vars = MemoryVars::new(cfg.clone(), &tensors, DType::F64, cpu).unwrap();
    let batch = graph::Batch::from_features(&top, &[&f]).unwrap();
    let loss = |v: &MemoryVars| -> Tensor {
        let (l, _) = graph::forward(&top, v, &batch, Vq::Constant).unwrap();
        (l.ce + (l.vq * 0.5).unwrap()).unwrap()
    };
    let grads = loss(&vars).backward().unwrap();
    let mut rng = Rng::new(99);
    let eps = 1e-5;
    for (name, var) in &vars.vars {
        let grad: Vec<f64> = grads
            .get(var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        for _ in 0..4 {
            let j = rng.below(base.len());
            let at = |delta: f64| -> f64 {
                let mut v = base.clone();
                v[j] += delta;
                var.set(&Tensor::from_vec(v, var.as_tensor().shape(), &Device::Cpu).unwrap())
                    .unwrap();
                loss(&vars).to_scalar::<f64>().unwrap()
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            at(0.0);
            let tol = 1e-6 + 1e-4 * fd.abs().max(grad[j].abs());
            assert!(
                (fd - grad[j]).abs() < tol,
                "{name}[{j}]: fd {fd} vs autograd {}",
                grad[j]
            );
        }
    }
}

/// Losses and logits of `batch`, as values.
fn run(top: &FrozenTop, vars: &MemoryVars, batch: &graph::Batch) -> (f32, f32, Vec<Vec<Vec<f32>>>) {
    let (l, logits) = graph::forward(top, vars, batch, Vq::Constant).unwrap();
    (
        l.ce.to_scalar().unwrap(),
        l.vq.to_scalar().unwrap(),
        logits.to_vec3().unwrap(),
    )
}

#[test]
fn a_batch_is_the_mean_of_its_examples() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.gguf");
    let t = tiny_gguf(&path, 9);
    let g = GgufFile::open(&path).unwrap();
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_cfg();
    let cpu = &Device::Cpu;
    let top =
        FrozenTop::from_tensors(model.config(), cfg.layers[0] + 1, &t, DType::F32, cpu).unwrap();
    let vars = MemoryVars::new(cfg.clone(), &live_weights(&cfg, 3), DType::F32, cpu).unwrap();
    let mut scratch = model.scratch(16, 1);
    // Two examples of other prompt and plan lengths.
    let (a, wa) = example();
    let b: Vec<u32> = (0..27u32).map(|i| (i * 11 + 3) % VOCAB as u32).collect();
    let fa = graph::extract(&model, &mut scratch, &cfg, None, &a, wa).unwrap();
    let fb = graph::extract(&model, &mut scratch, &cfg, None, &b, 22).unwrap();
    let one = |f: &graph::Features| {
        run(
            &top,
            &vars,
            &graph::Batch::from_features(&top, &[f]).unwrap(),
        )
    };
    let (ca, va, la) = one(&fa);
    let (cb, vb, lb) = one(&fb);
    let batch = graph::Batch::from_features(&top, &[&fa, &fb]).unwrap();
    assert_eq!(batch.plan_rows(), &[a.len() - 1 - wa, b.len() - 1 - 22]);
    let (c, v, l) = run(&top, &vars, &batch);
    assert!((c - (ca + cb) / 2.0).abs() < 1e-5, "ce {c} vs {ca}, {cb}");
    assert!((v - (va + vb) / 2.0).abs() < 1e-5, "vq {v} vs {va}, {vb}");
    let close = |x: &[Vec<f32>], y: &[Vec<f32>]| {
        x.iter()
            .zip(y)
            .all(|(p, q)| p.iter().zip(q).all(|(s, t)| (s - t).abs() < 1e-4))
    };
    assert!(close(&l[0][..la[0].len()], &la[0]));
    assert!(close(&l[1][..lb[0].len()], &lb[0]));
}

#[test]
fn the_graph_extracts_what_the_backbone_extracts() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.gguf");
    let t = tiny_gguf(&path, 10);
    let g = GgufFile::open(&path).unwrap();
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_cfg();
    let cpu = &Device::Cpu;
    let full = FrozenTop::from_tensors(model.config(), 0, &t, DType::F32, cpu).unwrap();
    let tensors = live_weights(&cfg, 5);
    let vars = MemoryVars::new(cfg.clone(), &tensors, DType::F32, cpu).unwrap();
    let mut scratch = model.scratch(16, 1);
    // Two examples sharing a 5-token prefix (which writes no memory), of other lengths.
    let (a, wa) = example();
    let mut b = a[..5].to_vec();
    b.extend((0..19u32).map(|i| (i * 13 + 1) % VOCAB as u32));
    let mut cache = KvCache::new(model.config(), 5);
    prefill(&model, &mut scratch, &mut cache, &a[..5], &mut ()).unwrap();
    let prefix = cache.freeze();
    let fa = graph::extract(&model, &mut scratch, &cfg, Some(&prefix), &a, wa).unwrap();
    let fb = graph::extract(&model, &mut scratch, &cfg, Some(&prefix), &b, 17).unwrap();
    let from_cpu = graph::Batch::from_features(&full, &[&fa, &fb]).unwrap();
    let ex = |tokens: &[u32], plan_start| graph::TokenExample {
        tokens: tokens.to_vec(),
        plan_start,
        from: 5,
    };
    let here = full.extract(&cfg, &[ex(&a, wa), ex(&b, 17)]).unwrap();
    let (c0, v0, l0) = run(&full, &vars, &from_cpu);
    let (c1, v1, l1) = run(&full, &vars, &here);
    // The backbone quantizes activations to 8 bits, the graph does not.
    assert!((c0 - c1).abs() < 0.02 * c0, "ce {c0} vs {c1}");
    assert!((v0 - v1).abs() < 0.05 * v0, "vq {v0} vs {v1}");
    let range = l0
        .iter()
        .flatten()
        .flatten()
        .fold(0f32, |m, x| m.max(x.abs()));
    for (x, y) in l0.iter().flatten().zip(l1.iter().flatten()) {
        for (p, q) in x.iter().zip(y) {
            assert!(
                (p - q).abs() < 0.05 * range,
                "logit {p} vs {q} (range {range})"
            );
        }
    }
    // A top without the blocks below the memory cannot extract.
    let top = FrozenTop::from_tensors(model.config(), 1, &t, DType::F32, cpu).unwrap();
    assert!(top.extract(&cfg, &[ex(&a, wa)]).is_err());
    assert!(full.extract(&cfg, &[ex(&a[..7], 6)]).is_err());
}

#[test]
fn the_adapter_is_the_identity_at_initialization() {
    let (_dir, g) = tiny_file(3);
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_adapter_cfg();
    cfg.check(model.config().layers).unwrap();
    let w = MemoryWeights::from_tensors(cfg.clone(), &init(&cfg, 11)).unwrap();
    let (tokens, w_len) = example();
    let base = plan_logits(&model, &tokens, 0, w_len, &mut ());
    let mut hook = AdapterHook::new(&w).unwrap();
    hook.begin(w_len);
    assert_eq!(base, plan_logits(&model, &tokens, 0, w_len, &mut hook));
    // Live weights change them; a memory module's weights are refused.
    let live = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 11)).unwrap();
    let mut hook = AdapterHook::new(&live).unwrap();
    hook.begin(w_len);
    assert_ne!(base, plan_logits(&model, &tokens, 0, w_len, &mut hook));
    let mem = MemoryWeights::from_tensors(tiny_cfg(), &init(&tiny_cfg(), 1)).unwrap();
    assert!(AdapterHook::new(&mem).is_err());
}

#[test]
fn adapter_hook_matches_the_training_graph() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.gguf");
    let t = tiny_gguf(&path, 5);
    let g = GgufFile::open(&path).unwrap();
    let model = Model::load(&g, 1).unwrap();
    let cfg = tiny_adapter_cfg();
    let w = MemoryWeights::from_tensors(cfg.clone(), &live_weights(&cfg, 21)).unwrap();
    let (tokens, w_len) = example();
    // With a shared prefix of 4 tokens: prompt rows are never adapted, so the prefix
    // computed without the hook changes nothing.
    for from in [0, 4] {
        let mut hook = AdapterHook::new(&w).unwrap();
        hook.begin(w_len);
        let got = plan_logits(&model, &tokens, from, w_len, &mut hook);
        let base = plan_logits(&model, &tokens, from, w_len, &mut ());
        let mut scratch = model.scratch(16, 1);
        let f = graph::extract(&model, &mut scratch, &cfg, None, &tokens, w_len).unwrap();
        let cpu = &Device::Cpu;
        let top = FrozenTop::from_tensors(model.config(), cfg.layers[0] + 1, &t, DType::F32, cpu)
            .unwrap();
        let vars = MemoryVars::new(cfg.clone(), &w.tensors(), DType::F32, cpu).unwrap();
        let batch = graph::Batch::from_features(&top, &[&f]).unwrap();
        let (losses, logits) = graph::forward(&top, &vars, &batch, Vq::StraightThrough).unwrap();
        assert!(losses.written.is_empty());
        assert_eq!(losses.vq.to_scalar::<f32>().unwrap(), 0.0);
        let want: Vec<Vec<f32>> = logits.squeeze(0).unwrap().to_vec2().unwrap();
        let (mut err, mut effect) = (0f32, 0f32);
        for ((a, b), z) in got.iter().zip(&want).zip(&base) {
            for ((x, y), z) in a.iter().zip(b).zip(z) {
                err = err.max((x - y).abs());
                effect = effect.max((x - z).abs());
            }
        }
        assert!(effect > 0.5, "adapter effect {effect}");
        assert!(
            err < 0.05 * effect,
            "graph vs hook: {err} (effect {effect})"
        );
    }
}
