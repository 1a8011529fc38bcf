//! Where gmmdet's iceoryx2 files live, and who can reach them.
//!
//! iceoryx2's defaults are shared by every user of the machine: its files go under
//! `/tmp/iceoryx2`, which whoever creates first owns, and its shared memory under `/dev/shm` with
//! the fixed prefix `iox2_`, including a node counter (`...global_mgmt`) that iceoryx2 makes
//! world-writable (0666) and that any local user can overwrite to stop every new node from
//! starting. So by default gmmdet puts its processes in a private domain per user:
//!
//! - a base directory, 0700 and refused unless it is a real directory of ours that no one else
//!   can enter: `$XDG_RUNTIME_DIR/gmmdet`, or else `/tmp/gmmdet-<uid>`; when another user holds
//!   that name in `/tmp` (a sticky directory: the owner cannot remove it), a fallback
//!   `/tmp/gmmdet-<uid>-<16 random hex>` whose name is kept in `$HOME/.cache/gmmdet/tmp-domain`,
//!   so no one else can know it in advance ([`fallback_base`]). A recorded fallback comes
//!   before `/tmp/gmmdet-<uid>`, so the user's processes never split; the user is told;
//! - the iceoryx2 root path `<base>/iceoryx2/`;
//! - a shared-memory prefix `iox2_<token>_`, the token 16 random hex digits kept in
//!   `<base>/domain` (0600), so another user cannot guess the names before they exist (a
//!   token whose node counter another user owns is replaced, [`token_not_taken`]);
//! - the node counter is created by gmmdet, 0600 from birth, before iceoryx2 would create it
//!   world-writable ([`Domain::prepare_node`]); a chmod after the fact would leave a window in
//!   which another user opens it and keeps the descriptor. A counter found damaged is an error
//!   naming the file.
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
use iceoryx2_bb_elementary::package_version::PackageVersion;
use iceoryx2_cal::hash::{sha1::Sha1, Hash};
use rustix::fs::{Mode, OFlags};

use super::IpcError;

/// Environment variable choosing the domain: unset (private, the default) or `iceoryx2`.
pub const DOMAIN_VAR: &str = "GMMDET_IPC_DOMAIN";

/// The file in the base that holds the domain's token.
const DOMAIN_FILE: &str = "domain";

/// Where, below `$HOME`, the name of a fallback base in `/tmp` is kept.
pub const FALLBACK_POINTER: &str = ".cache/gmmdet/tmp-domain";

/// The iceoryx2 configuration every gmmdet node of this process uses.
#[derive(Debug)]
pub struct Domain {
    config: Config,
    /// The node counter's file in `/dev/shm`, for a private domain (a shared one may be meant
    /// for other users: gmmdet leaves its files as iceoryx2 makes them).
    node_counter: Option<PathBuf>,
}

static DOMAIN: OnceLock<Result<Domain, String>> = OnceLock::new();

impl Domain {
    /// This process's domain, resolved on first use.
    pub fn get() -> Result<&'static Domain, IpcError> {
        DOMAIN
            .get_or_init(Self::resolve)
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
    /// The node counter iceoryx2 shares between the domain's processes (private domains).
    pub fn node_counter(&self) -> Option<&Path> {
        self.node_counter.as_deref()
    }

    /// Whether this is gmmdet's private domain (else iceoryx2's own configuration).
    pub fn is_private(&self) -> bool {
        self.node_counter.is_some()
    }

    /// The file holding a private domain's token (the prefix's secret part).
    pub fn token_file(&self) -> Option<PathBuf> {
        self.is_private()
            .then(|| self.root().with_file_name(DOMAIN_FILE))
    }

    /// The domain as an iceoryx2 configuration file, in iceoryx2's own TOML format: a plain
    /// iceoryx2 client (its Rust, C, C++ or Python bindings) that loads it joins the domain.
    pub fn iceoryx2_toml(&self) -> Result<String, IpcError> {
        toml::to_string(&self.config)
            .map_err(|e| IpcError::Domain(format!("writing its iceoryx2 configuration: {e}")))
    }

    fn resolve() -> Result<Domain, String> {
        match std::env::var(DOMAIN_VAR).as_deref() {
            Ok("iceoryx2") => Ok(Domain {
                config: Config::global_config().clone(),
                node_counter: None,
            }),
            Ok("") | Err(std::env::VarError::NotPresent) => Self::private(),
            Ok(other) => Err(format!(
                "{DOMAIN_VAR}={other:?}: expected unset (a private domain per user) or \"iceoryx2\""
            )),
            Err(e) => Err(format!("{DOMAIN_VAR}: {e}")),
        }
    }

    fn private() -> Result<Domain, String> {
        let base = private_base()?;
        let root = base.join("iceoryx2");
        ensure_private_dir(&root).map_err(|p| p.refusal(&root))?;
        let token_file = base.join(DOMAIN_FILE);
        let token = token_not_taken(&base, &token_file, domain_token(&token_file)?)?;
        let prefix = format!("iox2_{token}_");
        let mut config = Config::global_config().clone();
        let text = format!("{}/", root.display());
        let root_path = iceoryx2::prelude::Path::new(text.as_bytes())
            .map_err(|e| format!("{text}: not usable by iceoryx2: {e:?}"))?;
        config.global.set_root_path(&root_path);
        config.global.prefix = iceoryx2::prelude::FileName::new(prefix.as_bytes())
            .map_err(|e| format!("prefix {prefix}: {e:?}"))?;
        Ok(Domain {
            config,
            node_counter: Some(node_counter_path(&prefix)),
        })
    }

    /// Before every node: in a private domain, creates the node counter 0600 if it is not
    /// there yet, and refuses one that is damaged or not ours, naming it.
    pub fn prepare_node(&self) -> Result<(), IpcError> {
        match &self.node_counter {
            Some(path) => {
                let token_file = self.root().with_file_name(DOMAIN_FILE);
                create_node_counter(path).and_then(|()| check_node_counter(path, &token_file))
            }
            None => Ok(()),
        }
        .map_err(IpcError::Domain)
    }

    /// After a node starts: any node counter of the domain made by another program (iceoryx2
    /// itself makes it 0666) is closed to other users, with a warning (it was open until now).
    pub(crate) fn close_node_counter(&self) {
        if self.node_counter.is_none() {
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
            let Ok(meta) = std::fs::symlink_metadata(e.path()) else {
                continue;
            };
            if meta.uid() == uid && meta.mode() & 0o077 != 0 {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
                tracing::warn!(
                    "{}: was mode {:o}, open to other users (made by a program other than \
                     gmmdet); now 0600",
                    e.path().display(),
                    meta.mode() & 0o777
                );
            }
        }
    }
}

/// The base directory of this user's private domain (the module doc gives the order). Without
/// `XDG_RUNTIME_DIR` a recorded fallback comes first: once the user's processes moved there,
/// every later one follows, even when the squatter's directory is gone again (a fresh
/// `/tmp/gmmdet-<uid>` then would split the user's processes across two domains).
fn private_base() -> Result<PathBuf, String> {
    if let Some(dir) = std::env::var_os("XDG_RUNTIME_DIR").filter(|v| !v.is_empty()) {
        let base = PathBuf::from(dir).join("gmmdet");
        ensure_private_dir(&base).map_err(|p| p.refusal(&base))?;
        return Ok(base);
    }
    let uid = rustix::process::geteuid().as_raw();
    let tmp = PathBuf::from(format!("/tmp/gmmdet-{uid}"));
    let pointer = pointer_path();
    if let Some(pointer) = &pointer {
        if let Some(base) = usable_pointer(pointer, uid)? {
            warn_fallback(&tmp, "a fallback recorded earlier", &base, pointer);
            return Ok(base);
        }
    }
    let why = match ensure_private_dir(&tmp) {
        Ok(()) => return Ok(tmp),
        Err(DirProblem::Unusable(why)) => why,
        Err(p) => return Err(p.refusal(&tmp)),
    };
    let no_fallback = |e: String| {
        format!(
            "{}: {why}, and no fallback: {e}; set XDG_RUNTIME_DIR to a private directory of this \
             user's",
            tmp.display()
        )
    };
    let pointer = pointer.ok_or_else(|| no_fallback("HOME is not set".into()))?;
    let base = fallback_base(uid, &pointer).map_err(no_fallback)?;
    warn_fallback(&tmp, &format!("not usable: {why}"), &base, &pointer);
    Ok(base)
}

/// `$HOME/.cache/gmmdet/tmp-domain`, when HOME is set.
fn pointer_path() -> Option<PathBuf> {
    std::env::var_os("HOME")
        .filter(|h| !h.is_empty())
        .map(|h| PathBuf::from(h).join(FALLBACK_POINTER))
}

fn warn_fallback(tmp: &Path, why: &str, base: &Path, pointer: &Path) {
    tracing::warn!(
        "{}: {why}: this user's gmmdet domain is {} instead (recorded in {}); set XDG_RUNTIME_DIR \
         to a private directory to avoid /tmp",
        tmp.display(),
        base.display(),
        pointer.display()
    );
}

/// When another user holds `/tmp/gmmdet-<uid>` and no usable fallback is recorded: under an
/// exclusive lock beside the pointer (so that processes starting together agree), the one
/// recorded meanwhile, or a new `/tmp/gmmdet-<uid>-<random>` recorded in the pointer.
fn fallback_base(uid: u32, pointer: &Path) -> Result<PathBuf, String> {
    let dir = pointer.parent().expect("the pointer has a directory");
    if let Some(parent) = dir.parent() {
        std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    }
    ensure_private_dir(dir).map_err(|p| p.refusal(dir))?;
    let _lock = exclusive_lock(&pointer.with_extension("lock"))?;
    if let Some(base) = usable_pointer(pointer, uid)? {
        return Ok(base);
    }
    let made = make_fallback_dir(uid)?;
    replace_whole(pointer, &format!("{}\n", made.display()))
        .map_err(|e| format!("{}: {e}", pointer.display()))?;
    Ok(made)
}

/// The base a pointer names if it is a private directory of ours (made again under the same
/// name when it is gone).
fn usable_pointer(pointer: &Path, uid: u32) -> Result<Option<PathBuf>, String> {
    Ok(read_pointer(pointer, uid)?.filter(|base| ensure_private_dir(base).is_ok()))
}

/// An exclusive `flock` on `path` (created 0600), held until the file is dropped.
fn exclusive_lock(path: &Path) -> Result<File, String> {
    let err = |e: rustix::io::Errno| format!("{}: {e}", path.display());
    let fd = rustix::fs::open(
        path,
        OFlags::RDWR | OFlags::CREATE | OFlags::NOFOLLOW | OFlags::CLOEXEC,
        Mode::RUSR | Mode::WUSR,
    )
    .map_err(err)?;
    rustix::fs::flock(&fd, rustix::fs::FlockOperation::LockExclusive).map_err(err)?;
    Ok(File::from(fd))
}

/// A new private `/tmp/gmmdet-<uid>-<16 hex>`, under a name no one could have guessed.
fn make_fallback_dir(uid: u32) -> Result<PathBuf, String> {
    for _ in 0..16 {
        let dir = PathBuf::from(format!("/tmp/gmmdet-{uid}-{}", random_hex()));
        match std::fs::DirBuilder::new().mode(0o700).create(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(format!("{}: {e}", dir.display())),
        }
    }
    Err("no free name for a fallback directory in /tmp after 16 tries".into())
}

/// The base a pointer file names: `None` when there is none or it names no valid fallback.
fn read_pointer(pointer: &Path, uid: u32) -> Result<Option<PathBuf>, String> {
    let Some(text) = read_small(pointer).map_err(|e| format!("{}: {e}", pointer.display()))? else {
        return Ok(None);
    };
    let text = text.trim();
    let valid = text
        .strip_prefix(&format!("/tmp/gmmdet-{uid}-"))
        .is_some_and(is_token);
    Ok(valid.then(|| PathBuf::from(text)))
}

/// Replaces `path` whole with `text`: a temporary beside it, synced, renamed over it.
fn replace_whole(path: &Path, text: &str) -> std::io::Result<()> {
    let tmp = path.with_extension(format!("{}.tmp", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let written = create_exclusive(&tmp, Mode::RUSR | Mode::WUSR)
        .map_err(std::io::Error::from)
        .and_then(|mut f| {
            f.write_all(text.as_bytes())?;
            f.sync_all()
        })
        .and_then(|()| std::fs::rename(&tmp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Why a directory cannot be the domain's.
#[derive(Debug)]
enum DirProblem {
    /// It is there but not a private directory of ours (someone else may have made it).
    Unusable(String),
    /// It could not be made or looked at.
    Failed(String),
}

impl DirProblem {
    fn refusal(&self, dir: &Path) -> String {
        match self {
            DirProblem::Unusable(why) => format!(
                "{}: {why}; remove it, or set {DOMAIN_VAR}=iceoryx2",
                dir.display()
            ),
            DirProblem::Failed(why) => format!("{}: {why}", dir.display()),
        }
    }
}

/// The domain's token, unless another user owns its node counter: they made it after ours
/// vanished (a logout's `RemoveIPC`, a cleared `/dev/shm`) while the token file lived on, and
/// the user could not remove it from the sticky `/dev/shm`. The token is then given up for a
/// new one, under a lock so that the user's processes agree, with a warning.
fn token_not_taken(base: &Path, token_file: &Path, token: String) -> Result<String, String> {
    let owner = |t: &str| foreign_owner(&node_counter_path(&format!("iox2_{t}_")));
    if owner(&token).is_none() {
        return Ok(token);
    }
    let _lock = exclusive_lock(&base.join(format!("{DOMAIN_FILE}.lock")))?;
    for _ in 0..3 {
        let current = read_token(token_file)
            .map_err(|e| format!("{}: {e}", token_file.display()))?
            .ok_or_else(|| format!("{}: vanished", token_file.display()))?;
        let Some(uid) = owner(&current) else {
            return Ok(current);
        };
        tracing::warn!(
            "{}: owned by uid {uid}, another user, who made it after this user's was removed; \
             this user's gmmdet domain moves to a new token",
            node_counter_path(&format!("iox2_{current}_")).display()
        );
        replace_whole(token_file, &random_hex())
            .map_err(|e| format!("{}: {e}", token_file.display()))?;
    }
    Err(format!(
        "{}: every new token's node counter is another user's",
        token_file.display()
    ))
}

/// The owner of `path` when it exists and is not this user.
fn foreign_owner(path: &Path) -> Option<u32> {
    let uid = rustix::process::geteuid().as_raw();
    std::fs::symlink_metadata(path)
        .ok()
        .map(|m| m.uid())
        .filter(|&owner| owner != uid)
}

/// Creates `dir` 0700, or checks that the one there is a directory (not a link) of ours that
/// no one else may enter: a directory another user made first would let them in.
fn ensure_private_dir(dir: &Path) -> Result<(), DirProblem> {
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => return Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(DirProblem::Failed(format!("cannot create it: {e}"))),
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|e| DirProblem::Failed(e.to_string()))?;
    let uid = rustix::process::geteuid().as_raw();
    if !meta.file_type().is_dir() {
        return Err(DirProblem::Unusable("not a directory".into()));
    }
    if meta.uid() != uid {
        return Err(DirProblem::Unusable(format!(
            "owned by uid {}, not {uid}",
            meta.uid()
        )));
    }
    if meta.mode() & 0o077 != 0 {
        return Err(DirProblem::Unusable(format!(
            "mode {:o} lets other users in",
            meta.mode() & 0o777
        )));
    }
    Ok(())
}

/// The Rust type iceoryx2 0.10 stores in its node counter, whose name's hash is part of the
/// file's name (iceoryx2-cal's `path_for_with_type`).
const NODE_COUNTER_TYPE: &str = "iceoryx2::node::global_management_segment::State";

/// `/dev/shm/<prefix><sha1 of the type name>_node.<iceoryx2 major_minor_patch>.global_mgmt`:
/// where iceoryx2 keeps a domain's node counter (its `GlobalManagementSegment`), named as
/// iceoryx2 names it (`tests/service/ipc_security.rs` checks it is the file iceoryx2 opens).
pub fn node_counter_path(prefix: &str) -> PathBuf {
    let v = PackageVersion::get();
    let hash = Sha1::new(NODE_COUNTER_TYPE.as_bytes()).value();
    PathBuf::from(format!(
        "/dev/shm/{prefix}{}_node.{}_{}_{}.global_mgmt",
        hash.as_base64url(),
        v.major(),
        v.minor(),
        v.patch()
    ))
}

/// The node counter's bytes in iceoryx2's layout: the package version (the "initialised" mark
/// every opener checks), then the counter (u32) and padding.
fn node_counter_bytes() -> [u8; 16] {
    let mut b = [0u8; 16];
    b[..8].copy_from_slice(&PackageVersion::get().to_u64().to_le_bytes());
    b
}

/// Creates the node counter as iceoryx2 would, but never open to others: write-only while it
/// is filled in (iceoryx2's openers wait for the read bit), then 0600. There already: nothing.
fn create_node_counter(path: &Path) -> Result<(), String> {
    let err =
        |e: std::io::Error| format!("{}: creating iceoryx2's node counter: {e}", path.display());
    let mut f = match create_exclusive(path, Mode::WUSR) {
        Ok(f) => f,
        Err(rustix::io::Errno::EXIST) => return Ok(()),
        Err(e) => return Err(err(e.into())),
    };
    f.write_all(&node_counter_bytes())
        .map_err(err)
        .and_then(|()| rustix::fs::fchmod(&f, Mode::RUSR | Mode::WUSR).map_err(|e| err(e.into())))
}

/// Refuses a node counter another user owns, or whose version mark is not iceoryx2's (every
/// new node of the domain would fail, with an error that does not say why).
fn check_node_counter(path: &Path, token_file: &Path) -> Result<(), String> {
    let damaged = |what: String| {
        format!(
            "{}: iceoryx2's node counter is damaged ({what}); stop every gmmdet process of this \
             user, remove the file, and start again",
            path.display()
        )
    };
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(format!("{}: {e}", path.display())),
    };
    let uid = rustix::process::geteuid().as_raw();
    if !meta.file_type().is_file() {
        return Err(damaged("not a regular file".into()));
    }
    if meta.uid() != uid {
        return Err(format!(
            "{}: iceoryx2's node counter is owned by uid {}, not {uid}; remove {} to start a new \
             domain (a new token, so new names)",
            path.display(),
            meta.uid(),
            token_file.display()
        ));
    }
    if meta.mode() & 0o400 == 0 {
        return Ok(()); // being filled in by another process; iceoryx2 waits for it
    }
    let mut version = [0u8; 8];
    File::open(path)
        .and_then(|mut f| f.read_exact(&mut version))
        .map_err(|e| damaged(format!("unreadable: {e}")))?;
    let expected = PackageVersion::get().to_u64();
    let found = u64::from_le_bytes(version);
    if found != expected {
        return Err(damaged(format!(
            "version mark {found:#x}, expected {expected:#x}"
        )));
    }
    Ok(())
}

/// Opens a new file with O_EXCL, never through a symlink.
fn create_exclusive(path: &Path, mode: Mode) -> Result<File, rustix::io::Errno> {
    rustix::fs::open(
        path,
        OFlags::RDWR | OFlags::CREATE | OFlags::EXCL | OFlags::NOFOLLOW | OFlags::CLOEXEC,
        mode,
    )
    .map(File::from)
}

/// A small regular file's text, without following a symlink or waiting on a FIFO; `None`
/// when it does not exist.
fn read_small(path: &Path) -> Result<Option<String>, String> {
    let mut f = match rustix::fs::open(
        path,
        OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::CLOEXEC | OFlags::NONBLOCK,
        Mode::empty(),
    ) {
        Ok(fd) => File::from(fd),
        // Not there, or in a directory the user cannot reach (HOME=/dev/null, a HOME kept
        // across `su`): no file.
        Err(rustix::io::Errno::NOENT | rustix::io::Errno::NOTDIR | rustix::io::Errno::ACCESS) => {
            return Ok(None)
        }
        Err(e) => return Err(e.to_string()),
    };
    if !f.metadata().map_err(|e| e.to_string())?.is_file() {
        return Err("not a regular file; remove it".into());
    }
    let mut s = String::new();
    Read::by_ref(&mut f)
        .take(4096)
        .read_to_string(&mut s)
        .map_err(|e| e.to_string())?;
    Ok(Some(s))
}

fn random_hex() -> String {
    (0..8)
        .map(|_| format!("{:02x}", rand::random::<u8>()))
        .collect()
}

fn is_token(s: &str) -> bool {
    s.len() == 16 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// The domain's token: read from `file`, or made and written there first (by whichever
/// process gets there first: the file appears whole, through a hard link, or not at all).
fn domain_token(file: &Path) -> Result<String, String> {
    let err = |e: String| format!("{}: {e}", file.display());
    if let Some(token) = read_token(file).map_err(err)? {
        return Ok(token);
    }
    let token = random_hex();
    let tmp = file.with_extension(format!("{}.tmp", std::process::id()));
    let mut f = create_exclusive(&tmp, Mode::RUSR | Mode::WUSR)
        .map_err(|e| err(format!("creating {}: {e}", tmp.display())))?;
    f.write_all(token.as_bytes())
        .map_err(|e| err(e.to_string()))?;
    let linked = std::fs::hard_link(&tmp, file);
    let _ = std::fs::remove_file(&tmp);
    match linked {
        Ok(()) => Ok(token),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => read_token(file)
            .map_err(err)?
            .ok_or_else(|| err("vanished while it was read".into())),
        Err(e) => Err(err(e.to_string())),
    }
}

fn read_token(file: &Path) -> Result<Option<String>, String> {
    let Some(s) = read_small(file)? else {
        return Ok(None);
    };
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
    fn the_iceoryx2_configuration_file_reads_back_as_the_same_configuration() {
        let mut config = Config::global_config().clone();
        let root = iceoryx2::prelude::Path::new(b"/run/user/1000/gmmdet/iceoryx2/").unwrap();
        config.global.set_root_path(&root);
        config.global.prefix = iceoryx2::prelude::FileName::new(b"iox2_0123456789abcdef_").unwrap();
        let domain = Domain {
            config: config.clone(),
            node_counter: Some(node_counter_path("iox2_0123456789abcdef_")),
        };
        let text = domain.iceoryx2_toml().unwrap();
        assert!(text.contains("iox2_0123456789abcdef_"), "{text}");
        let back: Config = toml::from_str(&text).unwrap();
        assert_eq!(back, config);
    }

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
        let e = ensure_private_dir(&open).unwrap_err().refusal(&open);
        assert!(e.contains("mode 755 lets other users in"), "{e}");
        let link = d.path().join("link");
        std::os::unix::fs::symlink(&mine, &link).unwrap();
        let e = ensure_private_dir(&link).unwrap_err().refusal(&link);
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

    #[test]
    fn a_pointer_names_only_a_fallback_of_this_user() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("tmp-domain");
        assert_eq!(read_pointer(&p, 7).unwrap(), None);
        for bad in [
            "/tmp/gmmdet-8-0123456789abcdef",
            "/etc",
            "/tmp/gmmdet-7-../../x",
        ] {
            std::fs::write(&p, bad).unwrap();
            assert_eq!(read_pointer(&p, 7).unwrap(), None, "{bad}");
        }
        replace_whole(&p, "/tmp/gmmdet-7-0123456789abcdef\n").unwrap();
        assert_eq!(
            read_pointer(&p, 7).unwrap(),
            Some(PathBuf::from("/tmp/gmmdet-7-0123456789abcdef"))
        );
        assert_eq!(std::fs::metadata(&p).unwrap().mode() & 0o777, 0o600);
        // A FIFO there is refused at once, not waited on.
        std::fs::remove_file(&p).unwrap();
        rustix::fs::mknodat(
            rustix::fs::CWD,
            &p,
            rustix::fs::FileType::Fifo,
            Mode::RUSR | Mode::WUSR,
            0,
        )
        .unwrap();
        let e = read_pointer(&p, 7).unwrap_err();
        assert!(e.contains("not a regular file"), "{e}");
    }

    #[test]
    fn the_node_counter_is_born_private_and_a_damaged_one_is_named() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("node.global_mgmt");
        create_node_counter(&f).unwrap();
        assert_eq!(std::fs::metadata(&f).unwrap().mode() & 0o777, 0o600);
        assert_eq!(std::fs::read(&f).unwrap(), node_counter_bytes());
        create_node_counter(&f).unwrap(); // there already: left alone
        let token = d.path().join("domain");
        check_node_counter(&f, &token).unwrap();
        std::fs::write(&f, [0x5a; 16]).unwrap();
        let e = check_node_counter(&f, &token).unwrap_err();
        assert!(
            e.contains("node counter is damaged") && e.contains(&f.display().to_string()),
            "{e}"
        );
    }
}
