//! The size of one core's L2 cache, read once from the OS. The plan (`plan.rs`, its only
//! caller) weighs it: whether the component-lane packing is still cached after a frame's whole
//! tiles;
//! server cores differ here (1 MiB on Zen 4 and 5 and on Skylake-SP to Cascade Lake, 1.25 MiB
//! on Ice Lake-SP, 2 MiB from Sapphire Rapids on), so it is not a constant.

use std::path::Path;
use std::sync::OnceLock;

/// Assumed where the OS does not say: the smallest of the above, so that a model which may not
/// fit takes the path that does not need it to (the quad; a component-lane packing streamed
/// from L3 costs more than the quad's wasted lanes: docs/performance.md).
const FALLBACK: usize = 1 << 20;

/// One core's L2 in bytes: Linux's description of CPU 0's caches, else [`FALLBACK`].
pub(crate) fn core_l2() -> usize {
    static L2: OnceLock<usize> = OnceLock::new();
    *L2.get_or_init(|| {
        let dir = Path::new("/sys/devices/system/cpu/cpu0/cache");
        let l2 = from_sysfs(dir);
        match l2 {
            Some(bytes) => tracing::debug!(bytes, "L2 per core, from {}", dir.display()),
            None => tracing::debug!(bytes = FALLBACK, "L2 per core not described; assumed"),
        }
        l2.unwrap_or(FALLBACK)
    })
}

/// The level-2 data or unified cache among `dir`'s `index*` entries (files `level`, `type`,
/// `size`, as Linux lays them out).
fn from_sysfs(dir: &Path) -> Option<usize> {
    std::fs::read_dir(dir).ok()?.flatten().find_map(|entry| {
        let read = |file: &str| std::fs::read_to_string(entry.path().join(file)).ok();
        let level2 = read("level")?.trim() == "2";
        let holds_data = read("type")?.trim() != "Instruction";
        if level2 && holds_data {
            parse_size(&read("size")?)
        } else {
            None
        }
    })
}

/// `"1280K"`, `"2M"` or a plain byte count, as sysfs writes cache sizes.
fn parse_size(s: &str) -> Option<usize> {
    let s = s.trim();
    let (digits, unit) = match s.strip_suffix(['K', 'k']) {
        Some(d) => (d, 1 << 10),
        None => match s.strip_suffix('M') {
            Some(d) => (d, 1 << 20),
            None => (s, 1),
        },
    };
    digits.parse::<usize>().ok()?.checked_mul(unit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_as_sysfs_writes_them() {
        assert_eq!(parse_size("1280K\n"), Some(1280 << 10));
        assert_eq!(parse_size("2M"), Some(2 << 20));
        assert_eq!(parse_size("524288"), Some(524288));
        assert_eq!(parse_size("K"), None);
        assert_eq!(parse_size("1.5M"), None);
        assert_eq!(parse_size(""), None);
    }

    #[test]
    fn the_level_2_data_cache_is_found_among_the_entries() {
        let dir = std::env::temp_dir().join(format!("gmmdet-cache-{}", std::process::id()));
        // A directory left by an earlier run of this process id would hold stale entries.
        let _ = std::fs::remove_dir_all(&dir);
        let write = |index: &str, level: &str, kind: &str, size: &str| {
            let d = dir.join(index);
            std::fs::create_dir_all(&d).unwrap();
            for (file, text) in [("level", level), ("type", kind), ("size", size)] {
                std::fs::write(d.join(file), format!("{text}\n")).unwrap();
            }
        };
        write("index0", "1", "Data", "48K");
        write("index1", "1", "Instruction", "32K");
        write("index3", "3", "Unified", "49152K");
        assert_eq!(from_sysfs(&dir), None, "no level 2 yet");
        write("index2", "2", "Instruction", "64K");
        assert_eq!(
            from_sysfs(&dir),
            None,
            "an instruction cache does not count"
        );
        write("index4", "2", "Unified", "1280K");
        assert_eq!(from_sysfs(&dir), Some(1280 << 10));
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(from_sysfs(&dir), None, "no directory");
    }
}
