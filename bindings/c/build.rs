//! The ABI version has one source, the header users compile against (`include/gmmdet.h`'s
//! GMMDET_ABI_VERSION_MAJOR and _MINOR): this script reads it into `ABI_MAJOR` / `ABI_MINOR`
//! (`$OUT_DIR/abi.rs`, included by `src/version.rs`), and gives the shared library the soname
//! of its major, so a program linked against libgmmdet_c.so.1 never loads another major.

use std::path::PathBuf;

const HEADER: &str = "include/gmmdet.h";

/// The number of `#define NAME <digits>u` in the header.
fn defined(header: &str, name: &str) -> Result<u32, String> {
    let prefix = format!("#define {name} ");
    let line = header
        .lines()
        .find_map(|l| l.strip_prefix(&prefix))
        .ok_or_else(|| format!("{HEADER} defines no {name}"))?;
    let digits = line.trim().strip_suffix('u').unwrap_or(line.trim());
    digits
        .parse()
        .map_err(|e| format!("{HEADER}: {name} {digits:?} is not a number: {e}"))
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed={HEADER}");
    let versions = std::fs::read_to_string(HEADER)
        .map_err(|e| format!("{HEADER}: {e}"))
        .and_then(|h| {
            Ok((
                defined(&h, "GMMDET_ABI_VERSION_MAJOR")?,
                defined(&h, "GMMDET_ABI_VERSION_MINOR")?,
            ))
        });
    let (major, minor) = match versions {
        Ok(v) => v,
        Err(e) => {
            eprintln!("error: the C ABI version: {e}");
            std::process::exit(1);
        }
    };
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let consts = format!(
        "/// Changes with any incompatible change of the ABI (from {HEADER}).\n\
         pub const ABI_MAJOR: u32 = {major};\n\
         /// Changes when something is added (from {HEADER}).\n\
         pub const ABI_MINOR: u32 = {minor};\n"
    );
    if let Err(e) = std::fs::write(out.join("abi.rs"), consts) {
        eprintln!("error: writing {}: {e}", out.join("abi.rs").display());
        std::process::exit(1);
    }
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libgmmdet_c.so.{major}");
    }
}
