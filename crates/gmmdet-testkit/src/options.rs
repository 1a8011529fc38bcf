//! What the benches' command lines share, parsed by clap like the binary's: where the results
//! go, and the `--bench` flag `cargo bench` passes to every `harness = false` target. A bad
//! flag or value is clap's error naming it (exit 2), never a panic.

use std::path::PathBuf;

use clap::Args;

use crate::machine::Machine;
use crate::results::RunDir;

#[derive(Debug, Clone, Args)]
pub struct Common {
    /// The directory under which the run's dated directory (DATE-CPU-ISA/) is made.
    #[arg(long, value_name = "DIR", default_value = "bench/results")]
    pub out: PathBuf,
    /// Added by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    pub bench: bool,
}

impl Common {
    /// This run's directory for `machine`; exits naming the directory when it cannot be made.
    pub fn run_dir(&self, machine: &Machine) -> RunDir {
        RunDir::new(&self.out, machine).unwrap_or_else(|e| {
            eprintln!(
                "error: making a run directory under {}: {e}",
                self.out.display()
            );
            std::process::exit(1)
        })
    }
}
