//! `run-dir ROOT`: makes this machine's dated run directory under ROOT and prints its path, so
//! the Python benches put their results where the Rust ones do (one rule, in `results`).

use std::process::ExitCode;

use gmmdet_testkit::machine::Machine;
use gmmdet_testkit::results::RunDir;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [root] = args.as_slice() else {
        eprintln!("usage: run-dir ROOT");
        return ExitCode::from(2);
    };
    match RunDir::new(root.as_ref(), &Machine::this()) {
        Ok(run) => {
            println!("{}", run.path().display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("run-dir: making a run directory under {root}: {e}");
            ExitCode::FAILURE
        }
    }
}
