//! Compiles `proto/crease.proto` without a system `protoc`: protox parses it into a
//! FileDescriptorSet (embedded in every episode file) and prost-build generates the Rust types.

use std::path::PathBuf;

use prost::Message;

fn main() {
    println!("cargo:rerun-if-changed=proto/crease.proto");
    let descriptors =
        protox::compile(["crease.proto"], ["proto"]).expect("proto/crease.proto compiles");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    std::fs::write(
        out_dir.join("crease_descriptors.bin"),
        descriptors.encode_to_vec(),
    )
    .expect("OUT_DIR is writable");
    prost_build::Config::new()
        .compile_fds(descriptors)
        .expect("prost-build generates the crease messages");
}
