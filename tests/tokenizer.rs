//! The tokenizer rebuilt from the GGUF: PDDL text survives encode → decode unchanged,
//! control tokens written in the text become their single ids, and no prefix space or
//! BOS is added.

use nesypr::model::gguf::GgufFile;
use nesypr::model::tokenizer::Tokenizer;

fn tokenizer() -> Tokenizer {
    let g =
        GgufFile::open(&nesypr::assets::default_gguf()).expect("default GGUF (run tools/setup)");
    Tokenizer::from_gguf(&g).expect("tokenizer")
}

#[test]
fn pddl_text_round_trips() {
    let t = tokenizer();
    let dir = nesypr::assets::dir();
    for file in [
        "pddlgym/minecraft.pddl",
        "pddlgym/rearrangement.pddl",
        "pddlgym/glibrearrangement.pddl",
        "pddlgym/minecraft/problem0.pddl",
        "virtualhome/virtualhome.pddl",
        "alfworld/alfred.pddl",
    ] {
        let text = std::fs::read_to_string(dir.join(file)).expect(file);
        let ids = t.encode(&text).unwrap();
        assert!(
            ids.len() < text.len(),
            "{file}: {} tokens for {} bytes",
            ids.len(),
            text.len()
        );
        assert_eq!(t.decode(&ids).unwrap(), text, "{file}");
    }
}

#[test]
fn special_tokens_are_single_ids() {
    let t = tokenizer();
    assert_eq!(t.vocab_size(), 49152);
    assert_eq!((t.bos(), t.eos()), (Some(1), Some(2)));
    let start = t.token_id("<|im_start|>").unwrap();
    let end = t.token_id("<|im_end|>").unwrap();
    assert_eq!((start, end), (1, 2));
    assert!(t.control_tokens().contains(&0) && t.control_tokens().contains(&2));
    let ids = t
        .encode("<|im_start|>user\n(move loc-0-0)<|im_end|>")
        .unwrap();
    assert_eq!(ids[0], start);
    assert_eq!(*ids.last().unwrap(), end);
    assert_eq!(ids.iter().filter(|&&i| i == start || i == end).count(), 2);
    assert_eq!(
        t.decode(&ids).unwrap(),
        "<|im_start|>user\n(move loc-0-0)<|im_end|>"
    );
}

#[test]
fn no_prefix_space_and_digits_split() {
    let t = tokenizer();
    let a = t.encode("move").unwrap();
    let b = t.encode(" move").unwrap();
    assert_ne!(a, b, "a leading space must change the tokens");
    assert_eq!(t.decode(&a).unwrap(), "move");
    // SmolLM2 splits numbers into single digits.
    let ids = t.encode("2024").unwrap();
    assert_eq!(ids.len(), 4);
}
