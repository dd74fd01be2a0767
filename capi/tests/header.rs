//! The checked-in header is what cbindgen makes of the current source (CI runs this
//! test, so a stale include/hdvpd.h fails it). `HDVPD_BLESS=1` rewrites the header.

use std::path::Path;

#[test]
fn checked_in_header_matches_cbindgen() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config =
        cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(crate_dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut generated);
    let generated = String::from_utf8(generated).expect("UTF-8 header");
    let path = crate_dir.join("../include/hdvpd.h");
    if std::env::var_os("HDVPD_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write include/hdvpd.h");
        return;
    }
    let checked_in = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        checked_in == generated,
        "include/hdvpd.h differs from cbindgen's output for capi/src; regenerate it with \
         `HDVPD_BLESS=1 cargo test -p hdvpd-capi --test header` and commit it"
    );
}
