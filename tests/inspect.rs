//! `nesypr inspect` on the real default GGUF, on a file that is not GGUF, and on a
//! truncated copy: the summary is right, and bad files give a clear error, never a panic.

use std::process::Command;

fn inspect(path: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_nesypr"))
        .arg("inspect")
        .arg(path)
        .output()
        .expect("run nesypr")
}

#[test]
fn summarizes_the_default_model() {
    let out = inspect(&nesypr::assets::default_gguf());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in [
        "architecture:    llama",
        "layers:          30",
        "hidden size:     576",
        "heads:           9 (KV heads 3)",
        "vocabulary:      49152",
        "tokenizer:       gpt2 (pre smollm)",
        "Q4_1         210",
        "Q8_0           1",
        "F32           61",
    ] {
        assert!(stdout.contains(line), "missing {line:?} in\n{stdout}");
    }
}

fn assert_clean_failure(out: &std::process::Output, expected: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains(expected),
        "expected {expected:?} in {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn rejects_a_file_that_is_not_gguf() {
    let out = inspect(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("Cargo.toml")
            .as_path(),
    );
    assert_clean_failure(&out, "not a readable GGUF file");
}

#[test]
fn rejects_a_missing_file() {
    let out = inspect(std::path::Path::new("/nonexistent/model.gguf"));
    assert_clean_failure(&out, "/nonexistent/model.gguf");
}

#[test]
fn rejects_a_truncated_gguf() {
    let bytes =
        std::fs::read(nesypr::assets::default_gguf()).expect("default GGUF (run tools/setup)");
    let dir = tempfile::tempdir().unwrap();
    // Cut inside the tensor data, and inside the header: both must fail cleanly.
    for (name, len) in [("data.gguf", bytes.len() / 2), ("header.gguf", 4096)] {
        let path = dir.path().join(name);
        std::fs::write(&path, &bytes[..len]).unwrap();
        let out = inspect(&path);
        let expected = if len > 1 << 20 {
            "truncated GGUF"
        } else {
            "not a readable GGUF file"
        };
        assert_clean_failure(&out, expected);
    }
}
