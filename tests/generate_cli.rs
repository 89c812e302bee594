//! `nesypr generate` end to end on the default GGUF: a chat prompt gives llama.cpp's greedy
//! answer (see tests/fixtures/llamacpp-parity.json), a missing model file a clear error.

use std::process::Command;

fn nesypr(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .args(args)
        .output()
        .expect("run nesypr")
}

#[test]
fn generates_the_greedy_answer() {
    let model = nesypr::assets::default_gguf();
    let out = nesypr(&[
        "generate",
        "--model",
        model.to_str().unwrap(),
        "--prompt",
        "What is the capital of France?",
        "--chat",
        "--max-tokens",
        "16",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&out.stdout),
        "The capital of France is Paris.\n"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("16 prompt tokens"));
}

#[test]
fn missing_model_is_a_clear_error() {
    let out = nesypr(&[
        "generate",
        "--model",
        "/nonexistent/model.gguf",
        "--prompt",
        "hi",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/model.gguf"), "{err}");
}
