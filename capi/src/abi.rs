// The ABI version, in one place: included by build.rs (the soname's major) and by version.rs.
// It must equal GMMDET_ABI_VERSION_MAJOR / _MINOR in ipc_schemas/c/gmmdet.h (tests/ipc_schema.rs).

/// Changes with any incompatible change of the ABI.
pub const ABI_MAJOR: u32 = 1;
/// Changes when something is added.
pub const ABI_MINOR: u32 = 0;
