//! Where a bench's results go: a dated run directory per machine,
//! `<root>/<YYYY-MM-DD>-<cpu>-<isa>/` (root `bench/results` unless `--out`), so a run never
//! overwrites another day's or another machine's; each file written atomically.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::machine::Machine;

/// One run's directory.
#[derive(Debug, Clone)]
pub struct RunDir {
    path: PathBuf,
}

impl RunDir {
    /// `root/<today, UTC>-<machine slug>/`, created.
    pub fn new(root: &Path, machine: &Machine) -> std::io::Result<RunDir> {
        let day = jiff::Timestamp::now().strftime("%Y-%m-%d").to_string();
        let path = root.join(format!("{day}-{}", machine.slug()));
        std::fs::create_dir_all(&path)?;
        Ok(RunDir { path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes `name` in the run directory through a temporary file renamed over it: a reader
    /// (or a crash) never sees half a result.
    pub fn write(&self, name: &str, contents: impl AsRef<[u8]>) -> std::io::Result<PathBuf> {
        let target = self.path.join(name);
        let mut tmp = tempfile::NamedTempFile::new_in(&self.path)?;
        tmp.write_all(contents.as_ref())?;
        tmp.as_file().sync_all()?;
        tmp.persist(&target).map_err(|e| e.error)?;
        Ok(target)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_directory_is_dated_and_named_for_the_machine() {
        let root = tempfile::tempdir().unwrap();
        let m = Machine {
            cpu: "AMD EPYC".into(),
            isa: "avx2",
            cpus: 2,
            l2: None,
        };
        let run = RunDir::new(root.path(), &m).unwrap();
        let name = run
            .path()
            .file_name()
            .unwrap()
            .to_str()
            .unwrap()
            .to_string();
        assert!(name.ends_with("-amd-epyc-avx2"), "{name}");
        let day = &name[..10];
        assert!(
            jiff::civil::Date::strptime("%Y-%m-%d", day).is_ok(),
            "{name}"
        );
        let f = run.write("x.md", "one\n").unwrap();
        run.write("x.md", "two\n").unwrap();
        assert_eq!(std::fs::read_to_string(f).unwrap(), "two\n");
        let left: Vec<_> = std::fs::read_dir(run.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "no temporary file is left behind");
    }
}
