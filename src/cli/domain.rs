//! `gmmdet domain`: where this user's gmmdet processes meet (the iceoryx2 root path and
//! shared-memory prefix), and the iceoryx2 configuration file a plain iceoryx2 client loads to
//! meet them.

use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;

use anyhow::Context;
use gmmdet_core::output::OutputFile;
use gmmdet_ipc::domain::Domain;

use super::say;

#[derive(clap::Args)]
pub struct Args {
    /// Also write the domain as an iceoryx2 configuration file (iceoryx2's TOML format, mode
    /// 0600: it names the prefix), for a client on iceoryx2's own bindings to load.
    #[arg(long, value_name = "FILE")]
    iceoryx2_config: Option<PathBuf>,
    /// One JSON object instead of lines.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let domain = Domain::get()?;
    // Made now, 0600, so a plain iceoryx2 client started next finds the node counter there
    // instead of creating it world-writable.
    domain.prepare_node()?;
    if let Some(path) = &a.iceoryx2_config {
        write_config(domain, path)
            .with_context(|| format!("--iceoryx2-config {}", path.display()))?;
    }
    let root = domain.root();
    let token = domain.token_file();
    let counter = domain.node_counter();
    if a.json {
        let v = serde_json::json!({
            "private": domain.is_private(),
            "uid": rustix::process::getuid().as_raw(),
            "root_path": root,
            "prefix": domain.prefix(),
            "token_file": token,
            "node_counter": counter,
            "iceoryx2_config": a.iceoryx2_config,
        });
        say(&v.to_string());
        return Ok(());
    }
    let who = match domain.is_private() {
        true => format!(
            "private: only processes of uid {} reach it",
            rustix::process::getuid().as_raw()
        ),
        false => "iceoryx2's own configuration (GMMDET_IPC_DOMAIN=iceoryx2)".to_string(),
    };
    say(&format!("domain: {who}"));
    say(&format!("root path: {}", root.display()));
    say(&format!("prefix: {}", domain.prefix()));
    if let Some(t) = token {
        say(&format!("token file: {}", t.display()));
    }
    if let Some(c) = counter {
        say(&format!("node counter: {}", c.display()));
    }
    if let Some(p) = &a.iceoryx2_config {
        say(&format!("iceoryx2 config: {}", p.display()));
    }
    Ok(())
}

/// The configuration, written whole (a temporary file renamed over the target), 0600; never
/// over the domain's own files (its token, its node counter), nor into its iceoryx2 root.
fn write_config(domain: &Domain, path: &std::path::Path) -> anyhow::Result<()> {
    let text = domain.iceoryx2_toml()?;
    let own: Vec<PathBuf> = domain
        .token_file()
        .into_iter()
        .chain(domain.node_counter().map(PathBuf::from))
        .collect();
    let own: Vec<&std::path::Path> = own.iter().map(PathBuf::as_path).collect();
    let out = OutputFile::check(path, &own)?;
    let root = std::fs::canonicalize(domain.root()).unwrap_or_else(|_| domain.root());
    if out.target().starts_with(&root) {
        anyhow::bail!(
            "{} is inside the domain's iceoryx2 root {}: write it elsewhere",
            path.display(),
            root.display()
        );
    }
    let mut pending = out.begin()?;
    let file = pending.file();
    file.set_permissions(std::fs::Permissions::from_mode(0o600))
        .context("making it 0600")?;
    file.write_all(text.as_bytes()).context("writing it")?;
    pending.commit()?;
    Ok(())
}
