//! Regenerates `recorder/proto/crease.rs` (the Rust messages) and
//! `recorder/proto/crease.descriptors.bin` (the FileDescriptorSet every episode file embeds)
//! from `recorder/proto/crease.proto`, without a system `protoc`. Run it after editing the
//! schema: `cargo run --manifest-path recorder/proto/generate/Cargo.toml`.
//!
//! Both outputs are checked in so that building crease compiles no Protobuf compiler: protox,
//! prost-build and their parsers were about a minute of every fresh build. The first line of
//! `crease.rs` records a hash of the schema it came from; a recorder test fails when they differ.

use std::error::Error;
use std::path::Path;

use prost::Message;
use prost_build::Module;

fn main() -> Result<(), Box<dyn Error>> {
    let proto_dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()?;
    let descriptors = protox::compile(["crease.proto"], [&proto_dir])?;
    std::fs::write(
        proto_dir.join("crease.descriptors.bin"),
        descriptors.encode_to_vec(),
    )?;

    let requests = descriptors
        .file
        .into_iter()
        .map(|file| (Module::from_protobuf_package_name(file.package()), file))
        .collect();
    let mut modules = prost_build::Config::new().generate(requests)?;
    let code = modules
        .remove(&Module::from_protobuf_package_name("crease"))
        .ok_or("crease.proto generated no `crease` module")?;

    let schema = std::fs::read(proto_dir.join("crease.proto"))?;
    let header = format!(
        "// Generated from proto/crease.proto (FNV-1a {:016x}) by proto/generate.\n",
        fnv1a(&schema)
    );
    std::fs::write(proto_dir.join("crease.rs"), header + &code)?;
    println!("wrote {}", proto_dir.join("crease.rs").display());
    Ok(())
}

/// 64-bit FNV-1a: a stable hash that the recorder's test recomputes without a dependency.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |hash, &byte| {
        (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3)
    })
}
