//! Secret files: the MAVLink signing key and the Zenoh TLS private key.
//!
//! This module owns the rule every secret file obeys: it must be a regular file that neither
//! group nor others may read or write (as ssh insists for a private key), it is read with a
//! size limit, and neither its bytes nor anything derived from them ever reach a log line or
//! an error message. Errors name the file and what is wrong with it, nothing more.

use std::fs::File;
use std::io::Read;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

/// Opens `path` after checking that it is a regular file private to its owner.
///
/// # Errors
/// A sentence saying why the file is refused (missing, not a regular file, or open to
/// group or others, with the mode and the fix).
pub fn open_private(path: &Path) -> Result<File, String> {
    let file = File::open(path).map_err(|e| format!("cannot open it: {e}"))?;
    // The checks look at the opened file, so a swap between check and read is not possible.
    let metadata = file
        .metadata()
        .map_err(|e| format!("cannot inspect it: {e}"))?;
    if !metadata.is_file() {
        return Err("it is not a regular file".to_owned());
    }
    let mode = metadata.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(format!(
            "its mode {mode:03o} lets group or others read or change it; make it private to \
             the service user (chmod 600) or hand it over with systemd's LoadCredential="
        ));
    }
    Ok(file)
}

/// Reads a private file (see [`open_private`]) of at most `max_len` bytes.
///
/// # Errors
/// As [`open_private`], or the file is longer than `max_len` bytes or cannot be read.
pub fn read_private(path: &Path, max_len: usize) -> Result<Vec<u8>, String> {
    let file = open_private(path)?;
    let mut bytes = Vec::with_capacity(max_len + 1);
    file.take(max_len as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot read it: {e}"))?;
    if bytes.len() > max_len {
        return Err(format!("it is longer than {max_len} bytes"));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs::Permissions;

    fn write_with_mode(dir: &Path, name: &str, bytes: &[u8], mode: u32) -> std::path::PathBuf {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        std::fs::set_permissions(&path, Permissions::from_mode(mode)).unwrap();
        path
    }

    #[test]
    fn only_owner_only_files_are_read() {
        let dir = tempfile::tempdir().unwrap();
        for mode in [0o600, 0o400] {
            let path = write_with_mode(dir.path(), "ok", b"secret", mode);
            assert_eq!(read_private(&path, 16).unwrap(), b"secret");
            std::fs::remove_file(&path).unwrap();
        }
        for mode in [0o640, 0o604, 0o620, 0o602, 0o644] {
            let path = write_with_mode(dir.path(), "open", b"secret", mode);
            let err = read_private(&path, 16).unwrap_err();
            assert!(err.contains(&format!("mode {mode:03o}")), "{mode:o}: {err}");
            assert!(!err.contains("secret"), "{err}");
            std::fs::remove_file(&path).unwrap();
        }
    }

    #[test]
    fn directories_missing_files_and_long_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::set_permissions(dir.path(), Permissions::from_mode(0o700)).unwrap();
        assert!(
            read_private(dir.path(), 16)
                .unwrap_err()
                .contains("regular file")
        );
        let missing = read_private(&dir.path().join("none"), 16).unwrap_err();
        assert!(missing.contains("cannot open"), "{missing}");
        let path = write_with_mode(dir.path(), "long", &[7; 17], 0o600);
        assert!(
            read_private(&path, 16)
                .unwrap_err()
                .contains("longer than 16")
        );
        assert_eq!(read_private(&path, 17).unwrap().len(), 17);
    }
}
