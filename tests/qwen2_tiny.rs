//! The qwen2 branch (attention biases, rotary halves, a separate output head, every weight
//! type) on a tiny GGUF made here with candle's writer, against a plain f32 reference
//! forward written from the architecture's definition, on the dequantized weights.

use candle_core::quantized::gguf_file::{self, Value};
use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::{Device, Tensor};
use nesypr::model::generate::{argmax, prefill};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::KvCache;
use nesypr::model::llama::Model;

const D: usize = 64;
const FFN: usize = 128;
const HEADS: usize = 4;
const KV_HEADS: usize = 2;
const HD: usize = D / HEADS;
const VOCAB: usize = 96;
const LAYERS: usize = 2;
const EPS: f32 = 1e-6;
const BASE: f32 = 10_000.0;

struct Rng(u64);
impl Rng {
    fn f32(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.f32() * scale).collect()
    }
}

/// Name, dequantized values (row-major), shape, quantized tensor.
type Weights = Vec<(String, Vec<f32>, Vec<usize>, QTensor)>;

fn make_weights() -> Weights {
    let mut rng = Rng(42);
    let mut w = Weights::new();
    let mut add = |name: String, shape: Vec<usize>, dtype: GgmlDType, scale: f32, offset: f32| {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = rng.vec(n, scale).into_iter().map(|v| v + offset).collect();
        let t = Tensor::from_vec(data, shape.as_slice(), &Device::Cpu).unwrap();
        let q = QTensor::quantize(&t, dtype).unwrap();
        let deq: Vec<f32> = q
            .dequantize(&Device::Cpu)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        w.push((name, deq, shape, q));
    };
    add(
        "token_embd.weight".into(),
        vec![VOCAB, D],
        GgmlDType::Q8_0,
        1.0,
        0.0,
    );
    add(
        "output.weight".into(),
        vec![VOCAB, D],
        GgmlDType::Q4_1,
        0.5,
        0.0,
    );
    add(
        "output_norm.weight".into(),
        vec![D],
        GgmlDType::F32,
        0.2,
        1.0,
    );
    for i in 0..LAYERS {
        let n = |s: &str| format!("blk.{i}.{s}");
        add(n("attn_norm.weight"), vec![D], GgmlDType::F32, 0.2, 1.0);
        add(n("attn_q.weight"), vec![D, D], GgmlDType::Q4_0, 0.3, 0.0);
        add(n("attn_q.bias"), vec![D], GgmlDType::F32, 0.5, 0.0);
        add(
            n("attn_k.weight"),
            vec![KV_HEADS * HD, D],
            GgmlDType::Q8_0,
            0.3,
            0.0,
        );
        add(
            n("attn_k.bias"),
            vec![KV_HEADS * HD],
            GgmlDType::F32,
            0.5,
            0.0,
        );
        add(
            n("attn_v.weight"),
            vec![KV_HEADS * HD, D],
            GgmlDType::Q4_1,
            0.3,
            0.0,
        );
        add(
            n("attn_v.bias"),
            vec![KV_HEADS * HD],
            GgmlDType::F32,
            0.5,
            0.0,
        );
        add(
            n("attn_output.weight"),
            vec![D, D],
            GgmlDType::Q4_1,
            0.2,
            0.0,
        );
        add(n("ffn_norm.weight"), vec![D], GgmlDType::F32, 0.2, 1.0);
        add(
            n("ffn_gate.weight"),
            vec![FFN, D],
            GgmlDType::Q4_0,
            0.3,
            0.0,
        );
        add(n("ffn_up.weight"), vec![FFN, D], GgmlDType::Q4_1, 0.3, 0.0);
        add(
            n("ffn_down.weight"),
            vec![D, FFN],
            GgmlDType::Q8_0,
            0.2,
            0.0,
        );
    }
    w
}

fn write_gguf(path: &std::path::Path, w: &Weights) {
    let tokens = Value::Array((0..VOCAB).map(|i| Value::String(format!("t{i}"))).collect());
    let meta: Vec<(&str, Value)> = vec![
        ("general.architecture", Value::String("qwen2".into())),
        ("qwen2.block_count", Value::U32(LAYERS as u32)),
        ("qwen2.embedding_length", Value::U32(D as u32)),
        ("qwen2.feed_forward_length", Value::U32(FFN as u32)),
        ("qwen2.attention.head_count", Value::U32(HEADS as u32)),
        ("qwen2.attention.head_count_kv", Value::U32(KV_HEADS as u32)),
        ("qwen2.rope.freq_base", Value::F32(BASE)),
        ("qwen2.attention.layer_norm_rms_epsilon", Value::F32(EPS)),
        ("qwen2.context_length", Value::U32(128)),
        ("tokenizer.ggml.tokens", tokens),
    ];
    let meta: Vec<(&str, &Value)> = meta.iter().map(|(k, v)| (*k, v)).collect();
    let tensors: Vec<(&str, &QTensor)> = w.iter().map(|(n, _, _, q)| (n.as_str(), q)).collect();
    let mut f = std::fs::File::create(path).unwrap();
    gguf_file::write(&mut f, &meta, &tensors).unwrap();
}

/// The reference: f32 everywhere, two-pass softmax, one position at a time.
fn reference_logits(w: &Weights, tokens: &[u32]) -> Vec<f32> {
    let get = |name: &str| -> &Vec<f32> { &w.iter().find(|(n, ..)| n == name).unwrap().1 };
    let matvec = |m: &[f32], x: &[f32]| -> Vec<f32> {
        m.chunks_exact(x.len())
            .map(|r| r.iter().zip(x).map(|(a, b)| a * b).sum())
            .collect()
    };
    let norm = |x: &[f32], g: &[f32]| -> Vec<f32> {
        let ms = x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32;
        x.iter()
            .zip(g)
            .map(|(v, g)| v / (ms + EPS).sqrt() * g)
            .collect()
    };
    let rope = |x: &mut [f32], pos: usize| {
        for head in x.chunks_exact_mut(HD) {
            for i in 0..HD / 2 {
                let angle = pos as f32 * BASE.powf(-2.0 * i as f32 / HD as f32);
                let (s, c) = angle.sin_cos();
                let (a, b) = (head[i], head[i + HD / 2]);
                head[i] = a * c - b * s;
                head[i + HD / 2] = a * s + b * c;
            }
        }
    };
    let mut keys = vec![Vec::<Vec<f32>>::new(); LAYERS];
    let mut values = vec![Vec::<Vec<f32>>::new(); LAYERS];
    let mut last = Vec::new();
    for (pos, &t) in tokens.iter().enumerate() {
        let mut x = get("token_embd.weight")[t as usize * D..(t as usize + 1) * D].to_vec();
        for l in 0..LAYERS {
            let n = |s: &str| format!("blk.{l}.{s}");
            let h = norm(&x, get(&n("attn_norm.weight")));
            let add = |mut v: Vec<f32>, b: &[f32]| {
                v.iter_mut().zip(b).for_each(|(v, b)| *v += b);
                v
            };
            let mut q = add(matvec(get(&n("attn_q.weight")), &h), get(&n("attn_q.bias")));
            let mut k = add(matvec(get(&n("attn_k.weight")), &h), get(&n("attn_k.bias")));
            let v = add(matvec(get(&n("attn_v.weight")), &h), get(&n("attn_v.bias")));
            rope(&mut q, pos);
            rope(&mut k, pos);
            keys[l].push(k);
            values[l].push(v);
            let mut att = vec![0f32; D];
            for hh in 0..HEADS {
                let g = hh / (HEADS / KV_HEADS);
                let qh = &q[hh * HD..(hh + 1) * HD];
                let scores: Vec<f32> = keys[l]
                    .iter()
                    .map(|k| {
                        qh.iter()
                            .zip(&k[g * HD..(g + 1) * HD])
                            .map(|(a, b)| a * b)
                            .sum::<f32>()
                            / (HD as f32).sqrt()
                    })
                    .collect();
                let max = scores.iter().fold(f32::MIN, |a, &b| a.max(b));
                let e: Vec<f32> = scores.iter().map(|s| (s - max).exp()).collect();
                let z: f32 = e.iter().sum();
                for (p, ep) in e.iter().enumerate() {
                    for j in 0..HD {
                        att[hh * HD + j] += ep / z * values[l][p][g * HD + j];
                    }
                }
            }
            let o = matvec(get(&n("attn_output.weight")), &att);
            x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            let h = norm(&x, get(&n("ffn_norm.weight")));
            let gate = matvec(get(&n("ffn_gate.weight")), &h);
            let up = matvec(get(&n("ffn_up.weight")), &h);
            let act: Vec<f32> = gate
                .iter()
                .zip(&up)
                .map(|(g, u)| g / (1.0 + (-g).exp()) * u)
                .collect();
            let down = matvec(get(&n("ffn_down.weight")), &act);
            x.iter_mut().zip(&down).for_each(|(a, b)| *a += b);
        }
        last = x;
    }
    matvec(
        get("output.weight"),
        &norm(&last, get("output_norm.weight")),
    )
}

#[test]
fn tiny_qwen2_matches_the_f32_reference() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny-qwen2.gguf");
    let w = make_weights();
    write_gguf(&path, &w);
    let g = GgufFile::open(&path).unwrap();
    let m = Model::load(&g, 2).unwrap();
    assert_eq!(m.config().arch, "qwen2");
    let tokens: Vec<u32> = vec![3, 17, 42, 5, 88, 60, 1, 33, 33, 71];
    for n in [1, 4, tokens.len()] {
        let want = reference_logits(&w, &tokens[..n]);
        let mut s = m.scratch(3, 1);
        let mut c = KvCache::new(m.config(), 16);
        prefill(&m, &mut s, &mut c, &tokens[..n], &mut ()).unwrap();
        let got = s.logits();
        assert!(got.iter().all(|v| v.is_finite()));
        let range = want.iter().fold(f32::MIN, |a, &b| a.max(b))
            - want.iter().fold(f32::MAX, |a, &b| a.min(b));
        let diff = got
            .iter()
            .zip(&want)
            .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
        // 8-bit activations against f32 ones: measured 0.7% of the range for one token.
        assert!(
            diff <= 0.03 * range,
            "{n} tokens: max diff {diff}, range {range}"
        );
        assert_eq!(argmax(got), argmax(&want), "{n} tokens");
    }
}

#[test]
fn missing_tensor_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let w = make_weights();
    let path = dir.path().join("partial.gguf");
    let partial: Weights = w
        .into_iter()
        .filter(|(n, ..)| n != "blk.1.ffn_up.weight")
        .collect();
    write_gguf(&path, &partial);
    let g = GgufFile::open(&path).unwrap();
    let err = Model::load(&g, 1).err().expect("missing tensor");
    assert!(err.to_string().contains("blk.1.ffn_up.weight"), "{err}");
}
