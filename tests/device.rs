//! The device path (candle forward of the whole model) on the real SmolLM2 GGUF, run on
//! candle's CPU device in f32, against our CPU backbone: the same greedy tokens and logits
//! within the 8-bit activation noise of our kernels. On a GPU the same code runs in f16
//! (docs/device.md has the H100 figures).

use candle_core::{DType, Device};
use nesypr::decode::{Decoder, DeviceBranches, Rule};
use nesypr::model::device::DeviceModel;
use nesypr::model::generate::{Stop, generate};
use nesypr::model::gguf::GgufFile;
use nesypr::model::kv_cache::KvCache;
use nesypr::model::llama::Model;
use nesypr::model::tokenizer::Tokenizer;

#[test]
fn device_forward_agrees_with_the_cpu_backbone_on_smollm2() {
    let g =
        GgufFile::open(&nesypr::assets::default_gguf()).expect("default GGUF (run tools/setup)");
    let tok = Tokenizer::from_gguf(&g).unwrap();
    let model = Model::load(&g, 2).unwrap();
    let dev = DeviceModel::load(&g, None, &Device::Cpu, DType::F32, 256).unwrap();
    let dir = nesypr::assets::dir().join("pddlgym");
    let problem = std::fs::read_to_string(dir.join("minecraft_test/test_problem0.pddl")).unwrap();
    let prompt = tok
        .encode(&format!(
            "<|im_start|>user\nSolve this PDDL problem.\n{}<|im_end|>\n<|im_start|>assistant\n",
            &problem[..240]
        ))
        .unwrap();
    let stop = Stop {
        max_tokens: 8,
        tokens: tok.control_tokens().to_vec(),
    };
    let mut scratch = model.scratch(64, 1);
    let mut cache = KvCache::new(model.config(), 256);
    let mut first = Vec::new();
    let cpu = generate(
        &model,
        &mut scratch,
        &mut cache,
        &prompt,
        &stop,
        &mut (),
        &mut |done, l| {
            if done.is_empty() {
                first = l.to_vec();
            }
        },
    )
    .unwrap();

    let mut st = dev.state(1, 256, 1).unwrap();
    st.reset(None).unwrap();
    st.prompt(&dev, &prompt).unwrap();
    st.start(&dev, prompt[prompt.len() - 1]).unwrap();
    let got = st.logits().to_vec();
    let (lo, hi) = first
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let max = first
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    // Tolerance as for our SIMD vs scalar kernels (docs/model.md): 5 % of the logit range.
    assert!(
        max < 0.05 * (hi - lo),
        "max |Δ| {max} on a range of {}",
        hi - lo
    );

    let mut dec = Decoder::new(Rule::Greedy, dev.config().vocab, 8);
    let d = dec
        .run_on(
            &mut DeviceBranches {
                model: &dev,
                state: &mut st,
            },
            None,
            &stop,
            &[],
        )
        .unwrap();
    assert_eq!(d.tokens, cpu.tokens, "{:?}", tok.decode(&d.tokens));
}

/// Drafts on the device path: the multi-row pass that checks them gives the plan that
/// one row per pass gives, in fewer passes.
#[test]
fn device_drafts_change_the_passes_not_the_tokens() {
    let g =
        GgufFile::open(&nesypr::assets::default_gguf()).expect("default GGUF (run tools/setup)");
    let tok = Tokenizer::from_gguf(&g).unwrap();
    let dev = DeviceModel::load(&g, None, &Device::Cpu, DType::F32, 256).unwrap();
    let prompt = tok
        .encode(
            "<|im_start|>user\nRepeat these lines.\n(pick-up a)\n(stack a b)\n(pick-up c)\n\
             (stack c a)\n<|im_end|>\n<|im_start|>assistant\n",
        )
        .unwrap();
    let stop = Stop {
        max_tokens: 24,
        tokens: tok.control_tokens().to_vec(),
    };
    let decode = |draft: usize| {
        let mut st = dev.state(1, 256, 1).unwrap();
        st.reset(None).unwrap();
        st.prompt(&dev, &prompt).unwrap();
        st.start(&dev, prompt[prompt.len() - 1]).unwrap();
        let mut dec = Decoder::new(Rule::Greedy, dev.config().vocab, stop.max_tokens);
        dec.drafting(draft, prompt.len());
        let mut b = DeviceBranches {
            model: &dev,
            state: &mut st,
        };
        dec.run_on(&mut b, None, &stop, &[&prompt]).unwrap()
    };
    let (plain, fast) = (decode(0), decode(6));
    assert_eq!(plain.tokens, fast.tokens, "{:?}", tok.decode(&plain.tokens));
    assert!(
        fast.drafted > 0 && fast.forwards < plain.forwards,
        "{fast:?}"
    );
}
