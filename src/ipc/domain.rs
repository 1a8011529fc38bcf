//! Where gmmdet's iceoryx2 files live, and who can reach them.
//!
//! iceoryx2's defaults are shared by every user of the machine: its files go under
//! `/tmp/iceoryx2`, which whoever creates first owns, and its shared memory under `/dev/shm` with
//! the fixed prefix `iox2_`, including a `global_mgmt` file created world-writable (0666) that
//! any local user can overwrite to stop every new node from starting. So by default gmmdet puts
//! its processes in a private domain per user:
//!
//! - root path `<base>/iceoryx2/`, where `<base>` is `$XDG_RUNTIME_DIR/gmmdet` (a per-user
//!   0700 directory) or else `/tmp/gmmdet-<uid>`, created 0700 and refused unless it is a real
//!   directory of ours that no one else can enter;
//! - a shared-memory prefix `iox2_<token>_`, the token 16 random hex digits kept in
//!   `<base>/domain` (0600), so another user cannot guess the names before they exist;
//! - after a node starts, the domain's `global_mgmt` files are made 0600.
//!
//! Every gmmdet process of the user, Rust or Python (`gmmdet.ipc`), finds the same domain.
//! `GMMDET_IPC_DOMAIN=iceoryx2` uses iceoryx2's own configuration instead (its config file or
//! its defaults), to meet iceoryx2 programs that do not know gmmdet's domain.

use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use iceoryx2::config::Config;
use iceoryx2::prelude::SemanticString;
use rustix::fs::{Mode, OFlags};

use super::IpcError;

/// Environment variable choosing the domain: unset (private, the default) or `iceoryx2`.
pub const DOMAIN_VAR: &str = "GMMDET_IPC_DOMAIN";

/// The iceoryx2 configuration every gmmdet node of this process uses.
#[derive(Debug)]
pub struct Domain {
    config: Config,
    private: bool,
}

static DOMAIN: OnceLock<Result<Domain, String>> = OnceLock::new();

impl Domain {
    /// This process's domain, resolved on first use.
    pub fn get() -> Result<&'static Domain, IpcError> {
        DOMAIN
            .get_or_init(|| Self::resolve().map_err(|e| e.to_string()))
            .as_ref()
            .map_err(|e| IpcError::Domain(e.clone()))
    }

    pub fn config(&self) -> &Config {
        &self.config
    }
    /// The directory iceoryx2 keeps its files in (and gmmdet its scorer locks).
    pub fn root(&self) -> PathBuf {
        PathBuf::from(self.config.global.root_path().as_str())
    }
    /// The prefix of every file name of the domain, in the root and in `/dev/shm`.
    pub fn prefix(&self) -> &str {
        self.config.global.prefix.as_str()
    }

    fn resolve() -> Result<Domain, IpcError> {
        match std::env::var(DOMAIN_VAR).as_deref() {
            Ok("iceoryx2") => Ok(Domain {
                config: Config::global_config().clone(),
                private: false,
            }),
            Ok("") | Err(std::env::VarError::NotPresent) => Self::private(),
            Ok(other) => Err(IpcError::Domain(format!(
                "{DOMAIN_VAR}={other:?}: expected unset (a private domain per user) or \"iceoryx2\""
            ))),
            Err(e) => Err(IpcError::Domain(format!("{DOMAIN_VAR}: {e}"))),
        }
    }

    fn private() -> Result<Domain, IpcError> {
        let base = private_base();
        ensure_private_dir(&base)?;
        let root = base.join("iceoryx2");
        ensure_private_dir(&root)?;
        let token = domain_token(&base.join("domain"))?;
        let mut config = Config::global_config().clone();
        let as_path = |p: &Path| {
            let text = format!("{}/", p.display());
            iceoryx2::prelude::Path::new(text.as_bytes())
                .map_err(|e| IpcError::Domain(format!("{text}: not usable by iceoryx2: {e:?}")))
        };
        config.global.set_root_path(&as_path(&root)?);
        config.global.prefix =
            iceoryx2::prelude::FileName::new(format!("iox2_{token}_").as_bytes())
                .map_err(|e| IpcError::Domain(format!("prefix: {e:?}")))?;
        Ok(Domain {
            config,
            private: true,
        })
    }

    /// Makes the domain's `global_mgmt` files in `/dev/shm` 0600 (iceoryx2 creates them 0666).
    /// A private domain only: a shared one may be meant for other users.
    pub(crate) fn close_global_files(&self) {
        if !self.private {
            return;
        }
        let Ok(entries) = std::fs::read_dir("/dev/shm") else {
            return;
        };
        let uid = rustix::process::geteuid().as_raw();
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if !(name.starts_with(self.prefix()) && name.ends_with(".global_mgmt")) {
                continue;
            }
            if let Ok(meta) = e.metadata() {
                if meta.uid() == uid && meta.mode() & 0o077 != 0 {
                    let _ =
                        std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
                }
            }
        }
    }
}

fn private_base() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|v| !v.is_empty()) {
        Some(dir) => PathBuf::from(dir).join("gmmdet"),
        None => PathBuf::from(format!(
            "/tmp/gmmdet-{}",
            rustix::process::geteuid().as_raw()
        )),
    }
}

/// Creates `dir` 0700, or checks that the one there is a directory (not a link) of ours that
/// no one else may enter: a directory another user made first would let them in.
fn ensure_private_dir(dir: &Path) -> Result<(), IpcError> {
    let refuse = |why: String| {
        IpcError::Domain(format!(
            "{}: {why}; remove it, or set {DOMAIN_VAR}=iceoryx2",
            dir.display()
        ))
    };
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => return Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(refuse(format!("cannot create it: {e}"))),
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|e| refuse(e.to_string()))?;
    let uid = rustix::process::geteuid().as_raw();
    if !meta.file_type().is_dir() {
        return Err(refuse("not a directory".into()));
    }
    if meta.uid() != uid {
        return Err(refuse(format!("owned by uid {}, not {uid}", meta.uid())));
    }
    if meta.mode() & 0o077 != 0 {
        return Err(refuse(format!(
            "mode {:o} lets other users in",
            meta.mode() & 0o777
        )));
    }
    Ok(())
}

/// The domain's token: read from `file`, or made and written there first (by whichever
/// process gets there first: the file appears whole, through a hard link, or not at all).
fn domain_token(file: &Path) -> Result<String, IpcError> {
    let err = |e: String| IpcError::Domain(format!("{}: {e}", file.display()));
    if let Some(token) = read_token(file).map_err(&err)? {
        return Ok(token);
    }
    let token: String = (0..8)
        .map(|_| format!("{:02x}", rand::random::<u8>()))
        .collect();
    let tmp = file.with_extension(format!("{}.tmp", std::process::id()));
    let mut f = File::from(
        rustix::fs::open(
            &tmp,
            OFlags::WRONLY | OFlags::CREATE | OFlags::EXCL | OFlags::NOFOLLOW | OFlags::CLOEXEC,
            Mode::RUSR | Mode::WUSR,
        )
        .map_err(|e| err(format!("creating {}: {e}", tmp.display())))?,
    );
    f.write_all(token.as_bytes())
        .map_err(|e| err(e.to_string()))?;
    let linked = std::fs::hard_link(&tmp, file);
    let _ = std::fs::remove_file(&tmp);
    match linked {
        Ok(()) => Ok(token),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => read_token(file)
            .map_err(&err)?
            .ok_or_else(|| err("vanished while it was read".into())),
        Err(e) => Err(err(e.to_string())),
    }
}

fn read_token(file: &Path) -> Result<Option<String>, String> {
    let mut f = match rustix::fs::open(
        file,
        OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::CLOEXEC,
        Mode::empty(),
    ) {
        Ok(fd) => File::from(fd),
        Err(rustix::io::Errno::NOENT) => return Ok(None),
        Err(e) => return Err(e.to_string()),
    };
    let mut s = String::new();
    f.read_to_string(&mut s).map_err(|e| e.to_string())?;
    let token = s.trim();
    if token.len() == 16 && token.bytes().all(|b| b.is_ascii_hexdigit()) {
        Ok(Some(token.to_string()))
    } else {
        Err(format!("not a domain token: {token:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_someone_else_could_enter_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let mine = d.path().join("mine");
        ensure_private_dir(&mine).unwrap();
        ensure_private_dir(&mine).unwrap(); // there already, ours, 0700
        assert_eq!(std::fs::metadata(&mine).unwrap().mode() & 0o777, 0o700);
        let open = d.path().join("open");
        std::fs::DirBuilder::new()
            .mode(0o755)
            .create(&open)
            .unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
        let e = ensure_private_dir(&open).unwrap_err().to_string();
        assert!(e.contains("mode 755 lets other users in"), "{e}");
        let link = d.path().join("link");
        std::os::unix::fs::symlink(&mine, &link).unwrap();
        let e = ensure_private_dir(&link).unwrap_err().to_string();
        assert!(e.contains("not a directory"), "{e}");
    }

    #[test]
    fn the_token_is_made_once_and_read_after() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("domain");
        let a = domain_token(&f).unwrap();
        assert_eq!(a.len(), 16);
        assert_eq!(domain_token(&f).unwrap(), a);
        assert_eq!(std::fs::metadata(&f).unwrap().mode() & 0o777, 0o600);
        std::fs::write(&f, "not hex").unwrap();
        assert!(domain_token(&f).is_err());
    }
}
