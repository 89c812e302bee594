//! Parity with llama.cpp, an independent implementation, on the shipped Q4_1 GGUF: token
//! ids, the top logits after each fixed prompt and the greedy continuation, recorded once by
//! tools/parity-fixtures (llama-cpp-python 0.3.36) in tests/fixtures/llamacpp-parity.json.

use nesypr::model::generate::{Stop, StopReason, generate, prefill};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::KvCache;
use nesypr::model::llama::Model;
use nesypr::model::tokenizer::Tokenizer;
use serde_json::Value;

/// Largest difference allowed between our logit and llama.cpp's for each of its top 10.
const LOGIT_TOLERANCE: f32 = 0.5;

fn fixtures() -> Vec<Value> {
    let text = include_str!("fixtures/llamacpp-parity.json");
    let v: Value = serde_json::from_str(text).expect("fixture JSON");
    v["prompts"].as_array().expect("prompts").clone()
}

fn ids(v: &Value) -> Vec<u32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect()
}

fn setup() -> (Model, Tokenizer) {
    let g =
        GgufFile::open(&nesypr::assets::default_gguf()).expect("default GGUF (run tools/setup)");
    (
        Model::load(&g, 2).unwrap(),
        Tokenizer::from_gguf(&g).unwrap(),
    )
}

#[test]
fn token_ids_equal_llama_cpp() {
    let (_, t) = setup();
    for p in fixtures() {
        let text = p["text"].as_str().unwrap();
        assert_eq!(t.encode(text).unwrap(), ids(&p["ids"]), "{}", p["name"]);
    }
}

#[test]
fn top_logits_equal_llama_cpp_within_tolerance() {
    let (m, _) = setup();
    for p in fixtures() {
        let prompt = ids(&p["ids"]);
        let mut s = m.scratch(128, 1);
        let mut c = KvCache::new(m.config(), prompt.len());
        prefill(&m, &mut s, &mut c, &prompt, &mut ()).unwrap();
        let top = p["top"].as_array().unwrap();
        let mut worst = 0f32;
        for e in top {
            let (id, logit) = (
                e[0].as_u64().unwrap() as usize,
                e[1].as_f64().unwrap() as f32,
            );
            worst = worst.max((s.logits()[id] - logit).abs());
        }
        eprintln!("{}: worst top-10 logit difference {worst:.4}", p["name"]);
        assert!(
            worst <= LOGIT_TOLERANCE,
            "{}: worst top-10 logit difference {worst}",
            p["name"]
        );
        let best = top[0][0].as_u64().unwrap() as u32;
        assert_eq!(
            nesypr::model::generate::argmax(s.logits()),
            Some(best),
            "{}",
            p["name"]
        );
    }
}

#[test]
fn greedy_tokens_equal_llama_cpp() {
    let (m, _) = setup();
    for p in fixtures() {
        let prompt = ids(&p["ids"]);
        let want = ids(&p["greedy"]);
        let stop = Stop {
            max_tokens: want.len(),
            tokens: vec![0, 1, 2],
        };
        let mut s = m.scratch(128, 1);
        let mut c = KvCache::new(m.config(), prompt.len() + want.len());
        let g = generate(&m, &mut s, &mut c, &prompt, &stop, &mut (), &mut |_, _| {}).unwrap();
        // llama.cpp's list keeps the stop token it ended on.
        let mut got = g.tokens;
        if let StopReason::Token(t) = g.stop {
            got.push(t);
        }
        assert_eq!(got, want, "{}", p["name"]);
    }
}
