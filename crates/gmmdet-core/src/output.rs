//! Every file gmmdet writes goes through here, so that a run either replaces its output whole or
//! leaves it as it was:
//!
//! - [`OutputFile::check`] runs before any work: it follows symlinks to the file that will be
//!   replaced (the link stays a link; a dangling link's target is created), refuses a target that
//!   is one of the command's inputs (same device and inode) or is not a regular file (a device, a
//!   fifo, a directory, a socket), and proves the directory writable. It opens nothing that exists.
//! - [`OutputFile::begin`] makes a temporary file beside the target; [`PendingOutput::commit`]
//!   syncs it, renames it over the target and syncs the directory. A pending output dropped
//!   without a commit removes its temporary file.
//!
//! A replaced file keeps its permission bits; a new one gets the usual 0666 less the umask.

use std::fs::{File, Metadata, Permissions};
use std::io::{BufWriter, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

use tempfile::NamedTempFile;

/// Symlinks followed at most, as Linux's own limit (ELOOP).
const MAX_LINKS: usize = 40;
/// Temporary files are `.gmmdet-XXXXXX-<target name>`: hidden, ours, and ending in the target's
/// extension (the figures' encoder picks the image format from it).
const TEMP_PREFIX: &str = ".gmmdet-";

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{output} is the same file as the input {}; refusing to write over an input", input.display())]
    SameAsInput { output: String, input: PathBuf },
    #[error("{path} is a {kind}, not a regular file; refusing to write to it")]
    NotRegular { path: String, kind: &'static str },
    #[error("{} does not name a file", path.display())]
    NoFileName { path: PathBuf },
    #[error("{}: more than {MAX_LINKS} symbolic links to follow", path.display())]
    LinkLoop { path: PathBuf },
    #[error("{path}: {what}: {source}")]
    Io {
        path: String,
        what: String,
        source: std::io::Error,
    },
}

/// A checked output: where it goes, and the permissions to give it.
#[derive(Debug, Clone)]
pub struct OutputFile {
    given: PathBuf,
    /// The file that is replaced: `given` with every symlink resolved.
    target: PathBuf,
    /// `given`, and where it leads when that is elsewhere: for messages.
    shown: String,
    /// The replaced file's permission bits; `None` for a new file.
    keep: Option<Permissions>,
}

/// An output being written: a temporary file beside the target.
#[derive(Debug)]
pub struct PendingOutput<'a> {
    out: &'a OutputFile,
    temp: NamedTempFile,
}

impl OutputFile {
    /// Checks `path` as an output of a command that reads `inputs` (inputs that do not exist are
    /// skipped: reading them reports that). Nothing is written but a probe in the directory,
    /// removed at once.
    pub fn check(path: &Path, inputs: &[&Path]) -> Result<Self, OutputError> {
        let (target, linked) = resolve(path)?;
        let shown = match linked {
            true => format!("{} (-> {})", path.display(), target.display()),
            false => path.display().to_string(),
        };
        let keep = match std::fs::metadata(&target) {
            Ok(m) => {
                if let Some(kind) = special_kind(&m) {
                    return Err(OutputError::NotRegular { path: shown, kind });
                }
                if let Some(input) = inputs.iter().find(|i| is_same_file(&m, i)) {
                    return Err(OutputError::SameAsInput {
                        output: shown,
                        input: input.to_path_buf(),
                    });
                }
                Some(Permissions::from_mode(m.permissions().mode() & 0o777))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(source) => {
                return Err(OutputError::Io {
                    path: shown,
                    what: "reading its metadata".into(),
                    source,
                })
            }
        };
        let out = Self {
            given: path.to_owned(),
            target,
            shown,
            keep,
        };
        drop(out.begin()?);
        Ok(out)
    }

    /// The path as given.
    pub fn path(&self) -> &Path {
        &self.given
    }

    /// The file that is replaced (symlinks resolved).
    pub fn target(&self) -> &Path {
        &self.target
    }

    fn dir(&self) -> &Path {
        self.target.parent().expect("resolve joins a directory")
    }

    fn io(&self, what: impl Into<String>) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
        let what = what.into();
        move |source| OutputError::Io {
            path: self.shown.clone(),
            what,
            source,
        }
    }

    /// A temporary file beside the target, with the permissions the output will have.
    pub fn begin(&self) -> Result<PendingOutput<'_>, OutputError> {
        let name = self.target.file_name().expect("resolve keeps a file name");
        let mut suffix = std::ffi::OsString::from("-");
        suffix.push(name);
        let in_dir = || format!("creating a temporary file in {}", self.dir().display());
        let temp = tempfile::Builder::new()
            .prefix(TEMP_PREFIX)
            .suffix(&suffix)
            // Subject to the umask, as File::create.
            .permissions(Permissions::from_mode(0o666))
            .tempfile_in(self.dir())
            .map_err(self.io(in_dir()))?;
        if let Some(p) = &self.keep {
            temp.as_file()
                .set_permissions(p.clone())
                .map_err(self.io("setting the permissions of its replacement"))?;
        }
        Ok(PendingOutput { out: self, temp })
    }

    /// Writes the output through `write` (buffered), then commits it.
    pub fn write_with(
        &self,
        write: impl FnOnce(&mut BufWriter<&mut File>) -> std::io::Result<()>,
    ) -> Result<(), OutputError> {
        let mut pending = self.begin()?;
        let mut w = BufWriter::new(pending.file());
        write(&mut w)
            .and_then(|()| w.flush())
            .map_err(self.io("writing"))?;
        drop(w);
        pending.commit()
    }

    /// Writes `bytes` as the output, then commits it.
    pub fn write_bytes(&self, bytes: &[u8]) -> Result<(), OutputError> {
        self.write_with(|w| w.write_all(bytes))
    }
}

impl PendingOutput<'_> {
    /// The temporary file, to write into.
    pub fn file(&mut self) -> &mut File {
        self.temp.as_file_mut()
    }

    /// The temporary file's path, for writers that open the file themselves; it ends in the
    /// target's file name.
    pub fn temp_path(&self) -> &Path {
        self.temp.path()
    }

    /// Syncs the data, renames it over the target, syncs the directory (so the rename survives
    /// a crash).
    pub fn commit(self) -> Result<(), OutputError> {
        let out = self.out;
        self.temp
            .as_file()
            .sync_all()
            .map_err(out.io("syncing its replacement"))?;
        self.temp
            .persist(&out.target)
            .map_err(|e| e.error)
            .map_err(out.io("renaming its replacement into place"))?;
        File::open(out.dir())
            .and_then(|d| d.sync_all())
            .map_err(out.io(format!("syncing the directory {}", out.dir().display())))
    }
}

/// `path` with its symlinks followed, as an existing directory joined with a file name; and
/// whether a link was followed.
fn resolve(path: &Path) -> Result<(PathBuf, bool), OutputError> {
    let mut p = path.to_owned();
    for hops in 0..=MAX_LINKS {
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                let to = std::fs::read_link(&p).map_err(|source| OutputError::Io {
                    path: p.display().to_string(),
                    what: "reading the link".into(),
                    source,
                })?;
                // A relative link is relative to the link's own directory.
                p = parent(&p).join(to);
            }
            Ok(_) => return Ok((in_real_dir(&p)?, hops > 0)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok((in_real_dir(&p)?, hops > 0))
            }
            Err(source) => {
                return Err(OutputError::Io {
                    path: p.display().to_string(),
                    what: "reading its metadata".into(),
                    source,
                })
            }
        }
    }
    Err(OutputError::LinkLoop {
        path: path.to_owned(),
    })
}

/// `p`'s directory, canonical, joined with `p`'s file name (which is not a link).
fn in_real_dir(p: &Path) -> Result<PathBuf, OutputError> {
    let name = p
        .file_name()
        .ok_or_else(|| OutputError::NoFileName { path: p.to_owned() })?;
    let dir = parent(p);
    let dir = std::fs::canonicalize(dir).map_err(|source| OutputError::Io {
        path: p.display().to_string(),
        what: format!("its directory {}", dir.display()),
        source,
    })?;
    Ok(dir.join(name))
}

/// The directory part of `p`; "." for a bare file name.
fn parent(p: &Path) -> &Path {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// What a non-regular file is, for the refusal; `None` for a regular file.
fn special_kind(m: &Metadata) -> Option<&'static str> {
    let t = m.file_type();
    let kinds = [
        (t.is_dir(), "directory"),
        (t.is_char_device(), "character device"),
        (t.is_block_device(), "block device"),
        (t.is_fifo(), "fifo"),
        (t.is_socket(), "socket"),
    ];
    match t.is_file() {
        true => None,
        false => Some(
            kinds
                .into_iter()
                .find_map(|(is, kind)| is.then_some(kind))
                .unwrap_or("special file"),
        ),
    }
}

/// Whether `input` (links followed) is the file `output` describes.
fn is_same_file(output: &Metadata, input: &Path) -> bool {
    std::fs::metadata(input).is_ok_and(|i| i.dev() == output.dev() && i.ino() == output.ino())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    fn mode(p: &Path) -> u32 {
        std::fs::metadata(p).unwrap().permissions().mode() & 0o777
    }

    #[test]
    fn writes_a_new_file_and_leaves_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("o.json");
        let out = OutputFile::check(&p, &[]).unwrap();
        assert!(!p.exists(), "check writes nothing");
        assert_eq!(entries(dir.path()), Vec::<String>::new(), "probe removed");
        out.write_bytes(b"hello").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"hello");
        assert_eq!(entries(dir.path()), ["o.json"]);
        // The umask applies as to File::create.
        let reference = dir.path().join("ref");
        File::create(&reference).unwrap();
        assert_eq!(mode(&p), mode(&reference));
    }

    #[test]
    fn replacing_keeps_the_permission_bits() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m");
        std::fs::write(&p, "old").unwrap();
        std::fs::set_permissions(&p, Permissions::from_mode(0o640)).unwrap();
        OutputFile::check(&p, &[])
            .unwrap()
            .write_bytes(b"new")
            .unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        assert_eq!(mode(&p), 0o640);
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("o.json");
        std::fs::write(&p, "old").unwrap();
        let out = OutputFile::check(&p, &[]).unwrap();
        let e = out
            .write_with(|w| {
                w.write_all(b"half")?;
                Err(std::io::Error::other("disk on fire"))
            })
            .unwrap_err();
        assert!(
            e.to_string().contains("o.json: writing: disk on fire"),
            "{e}"
        );
        let pending = out.begin().unwrap();
        assert!(pending.temp_path().exists());
        assert!(pending.temp_path().to_str().unwrap().ends_with("-o.json"));
        drop(pending);
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(entries(dir.path()), ["o.json"]);
    }

    #[test]
    fn an_input_is_refused_by_any_name() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.json");
        std::fs::write(&input, "data").unwrap();
        let hard = dir.path().join("hard.json");
        std::fs::hard_link(&input, &hard).unwrap();
        let soft = dir.path().join("soft.json");
        std::os::unix::fs::symlink("in.json", &soft).unwrap();
        let dotted = dir.path().join(".").join("in.json");
        for out in [&input, &hard, &soft, &dotted] {
            let e = OutputFile::check(out, &[Path::new("/nonexistent"), &input]).unwrap_err();
            assert!(matches!(e, OutputError::SameAsInput { .. }), "{e}");
            let msg = e.to_string();
            assert!(msg.contains(out.to_str().unwrap()), "{msg}");
            assert!(msg.contains(input.to_str().unwrap()), "{msg}");
        }
        assert_eq!(std::fs::read(&input).unwrap(), b"data");
        // A different file is fine.
        OutputFile::check(&dir.path().join("other"), &[&input]).unwrap();
    }

    #[test]
    fn symlinks_are_followed_and_stay_links() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("real")).unwrap();
        std::fs::write(d.join("real/m"), "old").unwrap();
        std::os::unix::fs::symlink("real/m", d.join("link")).unwrap();
        std::os::unix::fs::symlink("link", d.join("link2")).unwrap();
        let out = OutputFile::check(&d.join("link2"), &[]).unwrap();
        assert_eq!(out.target(), d.canonicalize().unwrap().join("real/m"));
        out.write_bytes(b"new").unwrap();
        assert_eq!(std::fs::read(d.join("real/m")).unwrap(), b"new");
        assert!(d.join("link").symlink_metadata().unwrap().is_symlink());
        assert!(d.join("link2").symlink_metadata().unwrap().is_symlink());
        assert_eq!(entries(&d.join("real")), ["m"]);
        // A dangling link: its target is created.
        std::os::unix::fs::symlink("real/new", d.join("dangling")).unwrap();
        OutputFile::check(&d.join("dangling"), &[])
            .unwrap()
            .write_bytes(b"x")
            .unwrap();
        assert_eq!(std::fs::read(d.join("real/new")).unwrap(), b"x");
        assert!(d.join("dangling").symlink_metadata().unwrap().is_symlink());
        // A loop is an error, not a hang.
        std::os::unix::fs::symlink("loop", d.join("loop")).unwrap();
        let e = OutputFile::check(&d.join("loop"), &[]).unwrap_err();
        assert!(matches!(e, OutputError::LinkLoop { .. }), "{e}");
    }

    #[test]
    fn non_regular_files_are_refused_by_kind() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let made = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap();
        assert!(made.success());
        let link = dir.path().join("null");
        std::os::unix::fs::symlink("/dev/null", &link).unwrap();
        for (p, kind) in [
            (Path::new("/dev/null"), "character device"),
            (&fifo, "fifo"),
            (dir.path(), "directory"),
            (&link, "character device"),
        ] {
            let e = OutputFile::check(p, &[]).unwrap_err();
            let msg = e.to_string();
            assert!(matches!(e, OutputError::NotRegular { .. }), "{msg}");
            assert!(
                msg.contains(p.to_str().unwrap()) && msg.contains(kind),
                "{msg}"
            );
        }
        assert!(OutputFile::check(&link, &[])
            .unwrap_err()
            .to_string()
            .contains("(-> /dev/null)"));
    }

    #[test]
    fn a_missing_directory_or_no_file_name_is_named() {
        let e = OutputFile::check(Path::new("/nonexistent/dir/o.json"), &[]).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("/nonexistent/dir/o.json: its directory /nonexistent/dir: No such file"),
            "{msg}"
        );
        let e = OutputFile::check(Path::new("/tmp/.."), &[]).unwrap_err();
        assert!(matches!(e, OutputError::NoFileName { .. }), "{e}");
    }
}
