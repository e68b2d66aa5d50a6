//! Unpacking dataset archives (`.zip`, `.tar`, `.tar.gz`) safely.
//!
//! Entries must stay inside the destination (no absolute paths, no `..`, no links: zip-slip),
//! and the whole must expand to at most a configured number of bytes and entries (zip bombs).
//! Sizes are counted while writing, never trusted from headers.

use std::io::{Read, Write};
use std::path::{Component, Path, PathBuf};

/// Limits on what an archive may expand to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArchiveLimits {
    /// Total bytes written, at most.
    pub max_bytes: u64,
    /// Entries (files and directories), at most.
    pub max_entries: usize,
}

impl Default for ArchiveLimits {
    fn default() -> Self {
        Self {
            max_bytes: 8 << 30,
            max_entries: 200_000,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    /// Not a zip, tar or gzip'd tar.
    #[error("not a .zip, .tar or .tar.gz archive")]
    UnknownFormat,
    #[error("archive entry {0:?} escapes the archive root")]
    UnsafePath(String),
    #[error("archive entry {0:?} is a link; links are not accepted")]
    Link(String),
    #[error("archive expands past the limit of {limit} bytes")]
    TooLarge { limit: u64 },
    #[error("archive has more than {limit} entries")]
    TooManyEntries { limit: usize },
    #[error("archive is corrupt: {0}")]
    Corrupt(String),
    /// A file and a directory of the same name (`a` and `a/b`).
    #[error(
        "archive entry {0:?} clashes with another entry: a file and a directory of the same name"
    )]
    PathConflict(String),
    /// A name component over 255 bytes, or a path over 1024.
    #[error("archive entry {0:?} has a name longer than the file system allows")]
    NameTooLong(String),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

impl ArchiveError {
    /// Stable error code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::UnknownFormat => "archive_format_unknown",
            Self::UnsafePath(_) | Self::Link(_) => "archive_unsafe_path",
            Self::TooLarge { .. } | Self::TooManyEntries { .. } => "archive_too_large",
            Self::Corrupt(_) => "archive_corrupt",
            Self::PathConflict(_) => "archive_path_conflict",
            Self::NameTooLong(_) => "archive_name_too_long",
            Self::Io(_) => "archive_io",
        }
    }
}

/// Longest name component an entry may have, bytes (Linux file systems' NAME_MAX).
const MAX_NAME_BYTES: usize = 255;
/// Longest relative path an entry may have, bytes (the unpacked path must stay under PATH_MAX).
const MAX_PATH_BYTES: usize = 1024;

/// The relative path an entry may be written to, or an error for anything that could escape
/// or that the file system would refuse for its length.
fn safe_relative(name: &str) -> Result<Option<PathBuf>, ArchiveError> {
    if name.len() > MAX_PATH_BYTES {
        return Err(ArchiveError::NameTooLong(name.to_string()));
    }
    let mut out = PathBuf::new();
    for component in Path::new(name).components() {
        match component {
            Component::Normal(part) if part.len() > MAX_NAME_BYTES => {
                return Err(ArchiveError::NameTooLong(name.to_string()));
            }
            Component::Normal(part) => out.push(part),
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                return Err(ArchiveError::UnsafePath(name.to_string()));
            }
        }
    }
    Ok((!out.as_os_str().is_empty()).then_some(out))
}

/// What an I/O error while writing entry `name` means: a clash with another entry (a file
/// where a directory is, or the other way round), a name too long, or a server-side failure.
fn entry_error(name: &str, err: std::io::Error) -> ArchiveError {
    const EEXIST: i32 = 17;
    const ENOTDIR: i32 = 20;
    const EISDIR: i32 = 21;
    const ENAMETOOLONG: i32 = 36;
    match err.raw_os_error() {
        Some(EEXIST | ENOTDIR | EISDIR) => ArchiveError::PathConflict(name.to_string()),
        Some(ENAMETOOLONG) => ArchiveError::NameTooLong(name.to_string()),
        _ => ArchiveError::Io(err),
    }
}

/// Creates the directory of entry `name` (with its parents).
fn create_dir(name: &str, path: &Path) -> Result<(), ArchiveError> {
    std::fs::create_dir_all(path).map_err(|e| entry_error(name, e))?;
    // create_dir_all is content with an existing file's name only as a directory.
    if !path.is_dir() {
        return Err(ArchiveError::PathConflict(name.to_string()));
    }
    Ok(())
}

struct Budget {
    limits: ArchiveLimits,
    bytes: u64,
    entries: usize,
}

impl Budget {
    fn entry(&mut self) -> Result<(), ArchiveError> {
        self.entries += 1;
        if self.entries > self.limits.max_entries {
            return Err(ArchiveError::TooManyEntries {
                limit: self.limits.max_entries,
            });
        }
        Ok(())
    }

    /// Copies `reader` to `path`, counting bytes against the limit as they are written.
    fn write(
        &mut self,
        name: &str,
        reader: &mut dyn Read,
        path: &Path,
    ) -> Result<(), ArchiveError> {
        if let Some(parent) = path.parent() {
            create_dir(name, parent)?;
        }
        let mut file = std::fs::File::create(path).map_err(|e| entry_error(name, e))?;
        let mut buffer = vec![0u8; 1 << 16];
        loop {
            let n = reader
                .read(&mut buffer)
                .map_err(|e| ArchiveError::Corrupt(e.to_string()))?;
            if n == 0 {
                break;
            }
            self.bytes += n as u64;
            if self.bytes > self.limits.max_bytes {
                return Err(ArchiveError::TooLarge {
                    limit: self.limits.max_bytes,
                });
            }
            file.write_all(&buffer[..n])?;
        }
        Ok(())
    }
}

/// Unpacks `archive` into the empty directory `dest`, detecting the format from its first bytes.
/// Returns the number of bytes written.
pub fn unpack(archive: &Path, dest: &Path, limits: ArchiveLimits) -> Result<u64, ArchiveError> {
    let mut head = [0u8; 512];
    let n = std::fs::File::open(archive)?.read(&mut head)?;
    let head = &head[..n];
    let mut budget = Budget {
        limits,
        bytes: 0,
        entries: 0,
    };
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        unpack_zip(archive, dest, &mut budget)?;
    } else if head.starts_with(&[0x1f, 0x8b]) {
        let file = std::fs::File::open(archive)?;
        unpack_tar(flate2::read::GzDecoder::new(file), dest, &mut budget)?;
    } else if head.len() >= 262 && &head[257..262] == b"ustar" {
        unpack_tar(std::fs::File::open(archive)?, dest, &mut budget)?;
    } else {
        return Err(ArchiveError::UnknownFormat);
    }
    Ok(budget.bytes)
}

fn unpack_zip(archive: &Path, dest: &Path, budget: &mut Budget) -> Result<(), ArchiveError> {
    let mut zip = zip::ZipArchive::new(std::fs::File::open(archive)?)
        .map_err(|e| ArchiveError::Corrupt(e.to_string()))?;
    for i in 0..zip.len() {
        let mut entry = zip
            .by_index(i)
            .map_err(|e| ArchiveError::Corrupt(e.to_string()))?;
        budget.entry()?;
        let name = entry.name().to_string();
        if entry.is_symlink() {
            return Err(ArchiveError::Link(name));
        }
        let Some(relative) = safe_relative(&name)? else {
            continue;
        };
        let path = dest.join(relative);
        if entry.is_dir() {
            create_dir(&name, &path)?;
        } else {
            budget.write(&name, &mut entry, &path)?;
        }
    }
    Ok(())
}

fn unpack_tar(reader: impl Read, dest: &Path, budget: &mut Budget) -> Result<(), ArchiveError> {
    let mut tar = tar::Archive::new(reader);
    for entry in tar
        .entries()
        .map_err(|e| ArchiveError::Corrupt(e.to_string()))?
    {
        let mut entry = entry.map_err(|e| ArchiveError::Corrupt(e.to_string()))?;
        budget.entry()?;
        let name = entry
            .path()
            .map_err(|e| ArchiveError::Corrupt(e.to_string()))?
            .to_string_lossy()
            .into_owned();
        let kind = entry.header().entry_type();
        if kind.is_symlink() || kind.is_hard_link() {
            return Err(ArchiveError::Link(name));
        }
        let Some(relative) = safe_relative(&name)? else {
            continue;
        };
        let path = dest.join(relative);
        if kind.is_dir() {
            create_dir(&name, &path)?;
        } else if kind.is_file() {
            budget.write(&name, &mut entry, &path)?;
        }
        // Other entry kinds (pax headers, devices, fifos) are skipped.
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn zip_with(entries: &[(&str, &[u8])]) -> tempfile::NamedTempFile {
        let file = tempfile::NamedTempFile::new().unwrap();
        let mut zip = zip::ZipWriter::new(file.reopen().unwrap());
        for (name, data) in entries {
            zip.start_file(*name, zip::write::SimpleFileOptions::default())
                .unwrap();
            zip.write_all(data).unwrap();
        }
        zip.finish().unwrap();
        file
    }

    #[test]
    fn zip_slip_is_refused() {
        let archive = zip_with(&[("ok.txt", b"fine"), ("../evil.txt", b"gotcha")]);
        let dest = tempfile::tempdir().unwrap();
        let err = unpack(archive.path(), dest.path(), ArchiveLimits::default()).unwrap_err();
        assert_eq!(err.code(), "archive_unsafe_path");
        assert!(!dest.path().parent().unwrap().join("evil.txt").exists());
    }

    #[test]
    fn bombs_are_stopped_while_writing() {
        let zeros = vec![0u8; 4 << 20]; // compresses to a few KB
        let archive = zip_with(&[("a.bin", &zeros)]);
        assert!(std::fs::metadata(archive.path()).unwrap().len() < 100_000);
        let dest = tempfile::tempdir().unwrap();
        let limits = ArchiveLimits {
            max_bytes: 1 << 20,
            max_entries: 10,
        };
        let err = unpack(archive.path(), dest.path(), limits).unwrap_err();
        assert_eq!(err.code(), "archive_too_large");
    }

    #[test]
    fn tar_gz_round_trip_and_unknown_format() {
        let src = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(src.path().join("set/rgb")).unwrap();
        std::fs::write(src.path().join("set/rgb/a.png"), b"png").unwrap();
        let archive = tempfile::NamedTempFile::new().unwrap();
        {
            let gz = flate2::write::GzEncoder::new(
                archive.reopen().unwrap(),
                flate2::Compression::fast(),
            );
            let mut tar = tar::Builder::new(gz);
            tar.append_dir_all("set", src.path().join("set")).unwrap();
            tar.into_inner().unwrap().finish().unwrap();
        }
        let dest = tempfile::tempdir().unwrap();
        let bytes = unpack(archive.path(), dest.path(), ArchiveLimits::default()).unwrap();
        assert_eq!(bytes, 3);
        assert_eq!(
            std::fs::read(dest.path().join("set/rgb/a.png")).unwrap(),
            b"png"
        );
        let junk = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(junk.path(), b"hello, not an archive").unwrap();
        assert_eq!(
            unpack(junk.path(), dest.path(), ArchiveLimits::default())
                .unwrap_err()
                .code(),
            "archive_format_unknown"
        );
    }
}
