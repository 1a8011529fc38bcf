//! What allocates, counted by a global allocator (so these tests have a binary of their own):
//! the kernel, the scorer service's hot loop and the C ABI allocate nothing per batch; loading
//! a large set stays within its memory bound.

#[path = "../common/capi.rs"]
mod capi;
#[path = "../common/mod.rs"]
mod common;

#[global_allocator]
static GLOBAL: common::alloc::Counting = common::alloc::Counting;

mod capi_no_alloc;
mod load_memory;
mod no_alloc;
mod serve_no_alloc;
