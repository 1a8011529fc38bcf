//! The machine a figure was measured on, as every result names it: CPU model, the kernel's
//! instruction set, cores, L2, and the load average that says whether it was quiet.

use gmmdet_core::kernel::Isa;

/// This machine.
#[derive(Debug, Clone)]
pub struct Machine {
    /// `/proc/cpuinfo`'s model name.
    pub cpu: String,
    /// The instruction set the kernel chooses here (`GMMDET_ISA` aside).
    pub isa: &'static str,
    /// CPUs this process may run on.
    pub cpus: usize,
    /// `lscpu`'s L2 line, when it has one.
    pub l2: Option<String>,
}

impl Machine {
    pub fn this() -> Machine {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu = cpuinfo
            .lines()
            .find_map(|l| l.strip_prefix("model name"))
            .and_then(|l| l.split(':').nth(1))
            .map_or("unknown CPU", str::trim)
            .to_string();
        Machine {
            cpu,
            isa: Isa::detect().name(),
            cpus: std::thread::available_parallelism().map_or(0, |n| n.get()),
            l2: lscpu_field("L2 cache:"),
        }
    }

    /// One line: "AMD EPYC, 2 CPUs, avx2 kernel, L2 1 MiB (2 instances)".
    pub fn describe(&self) -> String {
        let l2 = self
            .l2
            .as_ref()
            .map_or(String::new(), |l| format!(", L2 {l}"));
        format!("{}, {} CPUs, {} kernel{l2}", self.cpu, self.cpus, self.isa)
    }

    /// The CPU and kernel as a directory name: "amd-epyc-avx2", "intel-xeon-2.60ghz-avx512".
    pub fn slug(&self) -> String {
        slug(&self.cpu, self.isa)
    }
}

/// Lower-case words of `cpu` without "(R)", "(TM)", "CPU", "Processor" and "@", then `isa`.
fn slug(cpu: &str, isa: &str) -> String {
    let lower = cpu.to_lowercase().replace("(r)", "").replace("(tm)", "");
    let words: Vec<String> = lower
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '.'))
        .filter(|w| !w.is_empty() && !matches!(*w, "cpu" | "processor"))
        .map(str::to_string)
        .collect();
    let mut s = words.join("-");
    if s.is_empty() {
        s = "unknown-cpu".into();
    }
    format!("{s}-{isa}")
}

fn lscpu_field(name: &str) -> Option<String> {
    let out = std::process::Command::new("lscpu").output().ok()?;
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| l.strip_prefix(name))
        .map(|v| v.trim().to_string())
}

/// `/proc/loadavg`'s three averages, and whether the 1-minute one says figures are not quiet
/// (above half the CPUs: something else ran beside the measurement).
pub fn load_average() -> (String, bool) {
    let text = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let three: Vec<&str> = text.split_whitespace().take(3).collect();
    let one: f64 = three.first().and_then(|v| v.parse().ok()).unwrap_or(0.0);
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let shown = if three.is_empty() {
        "unknown".to_string()
    } else {
        three.join(" ")
    };
    (shown, one > cpus / 2.0)
}

#[cfg(test)]
mod tests {
    use super::slug;

    #[test]
    fn a_cpu_model_becomes_a_directory_name() {
        assert_eq!(slug("AMD EPYC", "avx2"), "amd-epyc-avx2");
        assert_eq!(
            slug("Intel(R) Xeon(R) Processor @ 2.60GHz", "avx512"),
            "intel-xeon-2.60ghz-avx512"
        );
        assert_eq!(slug("", "portable"), "unknown-cpu-portable");
        assert!(!slug("a/../../etc", "neon").contains('/'));
    }
}
