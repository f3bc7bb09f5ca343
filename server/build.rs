// Gives every binary, test and bench of this crate an rpath to libtorch (see models/build.rs), and
// generates the gRPC code of proto/lmap/v1/planner.proto (server and client, plus the file
// descriptor set that the reflection service serves).
use std::path::PathBuf;

fn main() {
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.to_string_lossy());
    }
    // Links lmap's sgemm_ and puts it in the dynamic symbol table, so that libtorch's matrix products
    // bind to it (lmap_sgemm says why).
    println!("cargo:rustc-link-arg=-Wl,--undefined=sgemm_,--export-dynamic-symbol=sgemm_");
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    println!("cargo:rerun-if-changed=../proto/lmap/v1/planner.proto");
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("lmap_v1_descriptor.bin"))
        .compile_protos(&["../proto/lmap/v1/planner.proto"], &["../proto"])
        .expect("compiling proto/lmap/v1/planner.proto (needs protoc: apt-get install protobuf-compiler)");
}
