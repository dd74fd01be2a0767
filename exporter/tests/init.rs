//! `hdvpd-export init` writes weights that load and validate; bad arguments fail with
//! one readable line.

use std::process::Command;

use hdvpd_runtime::Weights;

#[test]
fn init_writes_valid_weights_for_each_variant() {
    let dir = std::env::temp_dir().join(format!("hdvpd-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for variant in ["interlacer", "performer-pct", "gnn"] {
        let out = dir.join(format!("{variant}.safetensors"));
        let o = Command::new(env!("CARGO_BIN_EXE_hdvpd-export"))
            .args([
                "init",
                "--preset",
                "small",
                "--variant",
                variant,
                "--seed",
                "3",
                "-o",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let w = Weights::load(&out).unwrap();
        assert_eq!(w.config().dynamics.variant.name(), variant);
        // The trainer's rule: the head starts at zero (an untrained model is static).
        assert!(w
            .get("dynamics.head.linear.weight")
            .iter()
            .all(|&v| v == 0.0));
    }
    let o = Command::new(env!("CARGO_BIN_EXE_hdvpd-export"))
        .args(["init", "--variant", "transformer", "-o"])
        .arg(dir.join("x.safetensors"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("unknown variant") && err.trim().lines().count() == 1,
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
