//! PSF bank: simulation, bit-exact round trips, and every kind of bad input on load.

// Test helpers panic on setup failures by design.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::fs;
use std::path::Path;

use asternav_core::bank::{BankSpec, MANIFEST_FILE, PsfBank};
use asternav_core::image_io::write_gray16_png;
use asternav_core::optics::{Aperture, Camera, PsfModel};
use ndarray::Array2;

fn small_spec() -> BankSpec {
    BankSpec {
        depths_m: vec![0.75, 1.5, 2.5],
        ..BankSpec::default()
    }
}

fn saved_bank(dir: &Path) -> PsfBank {
    let bank = PsfBank::simulate(&small_spec()).expect("simulate");
    bank.save(dir, false).expect("save");
    bank
}

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(dir.join(MANIFEST_FILE)).expect("read")).expect("json")
}

fn write_manifest(dir: &Path, value: &serde_json::Value) {
    fs::write(
        dir.join(MANIFEST_FILE),
        serde_json::to_string_pretty(value).expect("json"),
    )
    .expect("write");
}

fn load_error(dir: &Path) -> String {
    PsfBank::load(dir)
        .expect_err("load should fail")
        .to_string()
}

#[test]
fn default_bank_has_paper_depths_and_visible_dots() {
    let bank = PsfBank::simulate(&BankSpec::default()).expect("simulate");
    let depths: Vec<f64> = (0..9).map(|i| 0.5 + 0.25 * f64::from(i)).collect();
    assert_eq!(bank.depths_m(), depths.as_slice());
    assert_eq!(bank.images.dim(), (9, 288, 384));
    // The field of view holds a few hundred of the projector's dots; each spreads over
    // more pixels at greater depth, and the wall returns less light (albedo / Z²).
    let lit = |i: usize| bank.image(i).iter().filter(|&&v| v > 1e-4).count();
    assert!(
        lit(1) < lit(4) && lit(4) < lit(8),
        "{} {} {}",
        lit(1),
        lit(4),
        lit(8)
    );
    let total = |i: usize| bank.image(i).iter().map(|&v| f64::from(v)).sum::<f64>();
    let ratio = total(2) / total(8);
    // Z = 1.0 vs 2.5: (2.5/1)² = 6.25 less light, up to edge losses at the frame border.
    assert!((ratio / 6.25 - 1.0).abs() < 0.15, "energy ratio {ratio}");
    assert!(
        bank.images
            .iter()
            .all(|v| v.is_finite() && (0.0..=1.0).contains(v))
    );
}

#[test]
fn save_load_round_trip_is_bit_exact() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("bank");
    let bank = saved_bank(&dir);
    let loaded = PsfBank::load(&dir).expect("load");
    assert_eq!(loaded.images, bank.images);
    assert_eq!(loaded.manifest, bank.manifest);
    loaded
        .save(&tmp.path().join("again"), false)
        .expect("save again");
    let again = PsfBank::load(&tmp.path().join("again")).expect("load again");
    assert_eq!(again.images, bank.images);
    for file in &bank.manifest.files {
        assert_eq!(
            fs::read(dir.join(file)).expect("a"),
            fs::read(tmp.path().join("again").join(file)).expect("b")
        );
    }
}

#[test]
fn wave_and_open_banks_simulate() {
    for (aperture, model) in [
        (Aperture::open(), PsfModel::geometric()),
        (Aperture::levin(), PsfModel::wave()),
    ] {
        let spec = BankSpec {
            aperture,
            psf_model: model,
            depths_m: vec![1.0],
            ..BankSpec::default()
        };
        let bank = PsfBank::simulate(&spec).expect("simulate");
        assert!(bank.image(0).iter().any(|&v| v > 0.0));
    }
}

#[test]
fn existing_destination_is_not_overwritten_without_consent() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("bank");
    let bank = saved_bank(&dir);
    assert!(
        bank.save(&dir, false)
            .unwrap_err()
            .to_string()
            .contains("already exists")
    );
    bank.save(&dir, true).expect("overwrite");
    PsfBank::load(&dir).expect("still valid");
    let leftovers: Vec<_> = fs::read_dir(tmp.path())
        .expect("ls")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(
        leftovers.len(),
        1,
        "staging folders left behind: {leftovers:?}"
    );
}

#[test]
fn failed_save_leaves_nothing_behind() {
    let tmp = tempfile::tempdir().expect("tmp");
    let bank = PsfBank::simulate(&small_spec()).expect("simulate");
    let blocker = tmp.path().join("file");
    fs::write(&blocker, b"not a folder").expect("write");
    assert!(bank.save(&blocker.join("bank"), false).is_err());
    assert_eq!(fs::read_dir(tmp.path()).expect("ls").count(), 1);
}

#[test]
fn missing_file_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let bank = saved_bank(tmp.path().join("b").as_path());
    let dir = tmp.path().join("b");
    fs::remove_file(dir.join(&bank.manifest.files[1])).expect("rm");
    let err = load_error(&dir);
    assert!(
        err.contains(&bank.manifest.files[1]) && err.contains("missing"),
        "{err}"
    );
}

#[test]
fn missing_manifest_is_reported() {
    let tmp = tempfile::tempdir().expect("tmp");
    assert!(load_error(tmp.path()).contains("missing manifest"));
}

#[test]
fn extra_file_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    saved_bank(&dir);
    write_gray16_png(&dir.join("stray.png"), &Array2::zeros((288, 384))).expect("png");
    let err = load_error(&dir);
    assert!(err.contains("stray.png") && err.contains("extra"), "{err}");
}

#[test]
fn mismatched_size_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    let bank = saved_bank(&dir);
    let mut value = manifest(&dir);
    value.as_object_mut().expect("obj").remove("width_px");
    value.as_object_mut().expect("obj").remove("height_px");
    value.as_object_mut().expect("obj").remove("content_sha256");
    write_manifest(&dir, &value);
    write_gray16_png(
        &dir.join(&bank.manifest.files[2]),
        &Array2::zeros((96, 128)),
    )
    .expect("png");
    let err = load_error(&dir);
    assert!(
        err.contains(&bank.manifest.files[2]) && err.contains("128x96"),
        "{err}"
    );
}

#[test]
fn unsorted_and_duplicate_depths_are_rejected() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    saved_bank(&dir);
    let mut value = manifest(&dir);
    value["depths_m"] = serde_json::json!([0.75, 2.5, 1.5]);
    write_manifest(&dir, &value);
    assert!(load_error(&dir).contains("ascending"));
    value["depths_m"] = serde_json::json!([0.75, 1.5, 1.5]);
    write_manifest(&dir, &value);
    assert!(load_error(&dir).contains("duplicate depth 1.5"));
}

#[test]
fn wrong_bit_depth_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    let bank = saved_bank(&dir);
    let path = dir.join(&bank.manifest.files[0]);
    let file = fs::File::create(&path).expect("create");
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), 384, 288);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().expect("header");
    writer
        .write_image_data(&vec![0u8; 384 * 288])
        .expect("data");
    writer.finish().expect("finish");
    let err = load_error(&dir);
    assert!(
        err.contains(&bank.manifest.files[0]) && err.contains("8-bit"),
        "{err}"
    );
}

#[test]
fn corrupt_png_is_named() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    let bank = saved_bank(&dir);
    let path = dir.join(&bank.manifest.files[1]);
    let bytes = fs::read(&path).expect("read");
    fs::write(&path, &bytes[..bytes.len() / 2]).expect("truncate");
    let err = load_error(&dir);
    assert!(
        err.contains(&bank.manifest.files[1]) && err.contains("corrupt"),
        "{err}"
    );
    fs::write(&path, b"definitely not a png").expect("garbage");
    let err = load_error(&dir);
    assert!(err.contains("not a readable PNG"), "{err}");
}

#[test]
fn tampered_images_fail_the_hash() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    let bank = saved_bank(&dir);
    let mut pixels = Array2::<u16>::zeros((288, 384));
    pixels[[10, 10]] = 1;
    write_gray16_png(&dir.join(&bank.manifest.files[0]), &pixels).expect("png");
    assert!(load_error(&dir).contains("content_sha256"));
}

#[test]
fn malformed_manifest_is_reported() {
    let tmp = tempfile::tempdir().expect("tmp");
    let dir = tmp.path().join("b");
    saved_bank(&dir);
    fs::write(
        dir.join(MANIFEST_FILE),
        "{\"depths_m\": [1.0], \"filez\": []}",
    )
    .expect("write");
    let err = load_error(&dir);
    assert!(
        err.contains("bank.json") && err.contains("malformed"),
        "{err}"
    );
}

#[test]
fn invalid_camera_is_rejected_before_rendering() {
    let mut spec = small_spec();
    spec.camera = Camera::default();
    spec.camera.lens.focus_distance_m = 0.001;
    assert!(
        PsfBank::simulate(&spec)
            .unwrap_err()
            .to_string()
            .contains("focus_distance_m")
    );
}
