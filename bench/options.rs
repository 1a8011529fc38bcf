//! What the benches' command lines share, parsed by clap like the binary's: where the results
//! go, and the `--bench` flag `cargo bench` passes to every `harness = false` target. A bad
//! flag or value is clap's error naming it (exit 2), never a panic.

use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct Common {
    /// The directory the results files are written to.
    #[arg(long, value_name = "DIR", default_value = "bench/results")]
    pub out: PathBuf,
    /// Added by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    pub bench: bool,
}
