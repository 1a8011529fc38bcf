//! The C ABI and the C++ wrapper, built with a real compiler against a real `gmmdet serve`.

#[path = "../common/capi.rs"]
mod capi;
#[path = "../common/mod.rs"]
mod common;

mod c_abi;
mod capi_scorer;
mod capi_serve;
mod cpp_clients;
