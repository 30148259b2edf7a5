//! `bank_manifest`: a bank folder held in memory through `PsfBank::from_files`, which runs
//! `PsfBank::load`'s own checks: the manifest JSON, the file list, each 16-bit PNG, the
//! sizes and the content hash.
//!
//! The input is the manifest's text, then any number of files, each introduced by a line
//! `%%file NAME` (see `SEPARATOR`). PNG chunk CRCs are recomputed first, so that mutations
//! reach the decoder behind the CRC check. Beyond never panicking: a bank that loads has the
//! manifest's files, finite images of the recorded size and the hash it records.

use std::collections::BTreeMap;
use std::path::Path;

use asternav_core::bank::{MANIFEST_FILE, PsfBank};

use crate::input::with_png_crcs;

/// What starts each file after the manifest: `\n%%file NAME\n` then its bytes.
pub const SEPARATOR: &[u8] = b"\n%%file ";

/// The files of the folder `data` describes: the manifest, then each named file.
pub fn folder(data: &[u8]) -> BTreeMap<String, Vec<u8>> {
    let mut parts = split(data, SEPARATOR).into_iter();
    let mut files = BTreeMap::new();
    if let Some(manifest) = parts.next() {
        files.insert(MANIFEST_FILE.to_owned(), manifest.to_vec());
    }
    for part in parts {
        let (name, contents) = match part.iter().position(|&b| b == b'\n') {
            Some(end) => (&part[..end], &part[end + 1..]),
            None => (part, &[][..]),
        };
        files.insert(
            String::from_utf8_lossy(name).into_owned(),
            with_png_crcs(contents),
        );
    }
    files
}

fn split<'a>(data: &'a [u8], separator: &[u8]) -> Vec<&'a [u8]> {
    let mut parts = Vec::new();
    let mut rest = data;
    while let Some(at) = rest.windows(separator.len()).position(|w| w == separator) {
        parts.push(&rest[..at]);
        rest = &rest[at + separator.len()..];
    }
    parts.push(rest);
    parts
}

/// Loads the bank `data` describes; panics when a promise breaks.
pub fn run(data: &[u8]) {
    let bank = match PsfBank::from_files(Path::new("fuzz-bank"), &folder(data)) {
        Ok(bank) => bank,
        Err(error) => {
            assert!(!error.to_string().is_empty());
            return;
        }
    };
    let manifest = &bank.manifest;
    let (count, height, width) = bank.images.dim();
    assert_eq!(count, manifest.files.len());
    assert_eq!(count, manifest.depths_m.len());
    assert!(height > 0 && width > 0, "an empty bank loaded");
    assert_eq!(manifest.width_px, u32::try_from(width).ok());
    assert_eq!(manifest.height_px, u32::try_from(height).ok());
    assert!(
        manifest.depths_m.windows(2).all(|pair| pair[0] < pair[1]),
        "depths are not ascending: {:?}",
        manifest.depths_m
    );
    assert!(
        bank.images.iter().all(|v| v.is_finite()),
        "non-finite samples"
    );
    assert_eq!(
        manifest.content_sha256.as_deref(),
        Some(bank.content_sha256().as_str())
    );
}
