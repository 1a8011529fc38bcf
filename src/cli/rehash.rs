//! `gmmdet rehash`

use std::path::PathBuf;

use gmmdet_core::model::{Integrity, Model};

#[derive(clap::Args)]
pub struct Args {
    /// Model file, typically one written before gmmdet recorded content hashes.
    model: PathBuf,
    /// Write the hashed model here instead of over MODEL.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    // Fully validated first: a hash is only added to a model that loads.
    let (model, integrity) = Model::load_checked(&a.model)?;
    let out = a.out.as_ref().unwrap_or(&a.model);
    model.save(out)?;
    let was = match integrity {
        Integrity::NoHash => "added",
        Integrity::Verified => "rewritten (the input's hash was verified)",
    };
    out!(
        "wrote {}: content hash sha256 {} {was}",
        out.display(),
        model.content_hash()
    );
    Ok(())
}
