//! The shared library's soname carries the ABI major, so a program linked against
//! libgmmdet_c.so.1 never loads a library of another major.

include!("src/abi.rs");

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=src/abi.rs");
    let _ = ABI_MINOR;
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libgmmdet_c.so.{ABI_MAJOR}");
    }
}
