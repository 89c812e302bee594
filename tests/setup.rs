//! `tools/setup --check` accepts the fetched assets and spots a corrupted file by its hash.

use std::path::Path;
use std::process::Command;

fn setup_check(assets: &Path) -> std::process::Output {
    Command::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/setup"))
        .args(["--check", "--assets"])
        .arg(assets)
        .output()
        .expect("run tools/setup")
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn check_accepts_fetched_assets_and_spots_corruption() {
    let assets = nesypr::assets::dir();
    let out = setup_check(&assets);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let dir = tempfile::tempdir().unwrap();
    for group in ["pddlgym", "virtualhome", "alfworld"] {
        copy_tree(&assets.join(group), &dir.path().join(group));
    }
    // Link the large model instead of copying it: --check only reads it.
    std::fs::create_dir_all(dir.path().join("smollm2")).unwrap();
    for f in ["SmolLM2-135M-Instruct.Q4_1.gguf", ".stamp.json"] {
        std::os::unix::fs::symlink(
            assets.join("smollm2").join(f),
            dir.path().join("smollm2").join(f),
        )
        .unwrap();
    }
    assert!(setup_check(dir.path()).status.success());

    let victim = dir.path().join("pddlgym/minecraft_test/test_problem7.pddl");
    let text = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &text[..text.len() / 2]).unwrap();
    let out = setup_check(dir.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("minecraft_test/test_problem7.pddl is missing or corrupted"),
        "{stderr}"
    );
}
