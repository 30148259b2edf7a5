//! The committed fuzz inputs, replayed in `cargo test` through the fuzz targets' own
//! harnesses (included from `fuzz/src/` by path, so there is one copy of each): every input
//! that once crashed (`fuzz/regressions/<target>/`) and every seed (`fuzz/corpus/<target>/`)
//! must pass each harness's checks. How to fuzz: docs/hardening.md.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Cursor;
use std::path::{Path, PathBuf};

use asternav_core::image_io::decode_gray_png;

#[path = "../../../fuzz/src/bank_manifest.rs"]
mod bank_manifest;
#[path = "../../../fuzz/src/frame_decoders.rs"]
mod frame_decoders;
// Some helpers serve only the harnesses that need `onboard-parsers`.
#[cfg_attr(not(feature = "onboard-parsers"), allow(dead_code))]
#[path = "../../../fuzz/src/input.rs"]
mod input;
#[cfg(feature = "onboard-parsers")]
#[path = "../../../fuzz/src/mavlink_stream.rs"]
mod mavlink_stream;
#[cfg(feature = "onboard-parsers")]
#[path = "../../../fuzz/src/onboard_config.rs"]
mod onboard_config;
#[path = "../../../fuzz/src/telemetry_decoder.rs"]
mod telemetry_decoder;

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz")
}

/// Runs every committed input of `target` through `run`; returns how many there were.
fn replay(target: &str, run: fn(&[u8])) -> usize {
    let mut count = 0;
    for kind in ["regressions", "corpus"] {
        let dir = fuzz_dir().join(kind).join(target);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut files: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).collect();
        files.sort();
        for file in files {
            let bytes = std::fs::read(&file).unwrap();
            let outcome = std::panic::catch_unwind(|| run(&bytes));
            assert!(outcome.is_ok(), "{} fails its harness", file.display());
            count += 1;
        }
    }
    count
}

#[test]
fn bank_manifest_inputs_pass() {
    assert!(replay("bank_manifest", bank_manifest::run) > 0);
}

#[test]
fn frame_decoder_inputs_pass() {
    assert!(replay("frame_decoders", frame_decoders::run) > 0);
}

#[test]
fn telemetry_decoder_inputs_pass() {
    assert!(replay("telemetry_decoder", telemetry_decoder::run) > 0);
}

#[cfg(feature = "onboard-parsers")]
#[test]
fn mavlink_stream_inputs_pass() {
    assert!(replay("mavlink_stream", mavlink_stream::run) > 0);
}

#[cfg(feature = "onboard-parsers")]
#[test]
fn onboard_config_inputs_pass() {
    assert!(replay("onboard_config", onboard_config::run) > 0);
}

/// Found by `frame_decoders` in its first seconds: a 74-byte PNG whose header declares
/// 255 × 1 275 068 416 pixels made the decoder allocate 325 GB for them and abort.
#[test]
fn a_png_declaring_a_gigapixel_frame_is_refused_before_any_allocation() {
    let path = fuzz_dir().join("regressions/frame_decoders/png_header_declares_1275068416_rows");
    let bytes = input::with_png_crcs(&std::fs::read(&path).unwrap()[1..]);
    let error = decode_gray_png(Cursor::new(bytes), &path)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("255x1275068416 px is more than the 33554432 pixels"),
        "{error}"
    );
}
