//! Compiles proto/bellows/v1/*.proto with protox (a pure-Rust protobuf
//! compiler: no protoc on the build machine) and generates the tonic code.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "proto/bellows/v1/joint.proto",
        "proto/bellows/v1/runs.proto",
        "proto/bellows/v1/control.proto",
        "proto/bellows/v1/calibration.proto",
    ];
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(files, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    // Kept for gRPC server reflection.
    std::fs::write(out.join("bellows_descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    // ReadRunResponse is written by hand, to carry samples the server has
    // already encoded (src/read.rs says why).
    tonic_prost_build::configure()
        .codec_path("crate::codec::SliceCodec")
        .extern_path(".bellows.v1.ReadRunResponse", "crate::read::ReadRunResponse")
        .compile_fds(fds)?;
    Ok(())
}
