// Gives every binary, test and bench of this crate an rpath to libtorch, so that nothing needs
// LD_LIBRARY_PATH at run time. torch-sys exports its library folder as DEP_TCH_LIBTORCH_LIB.
fn main() {
    if let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.to_string_lossy());
    }
    // Links lmap's sgemm_ and puts it in the dynamic symbol table, so that libtorch's matrix products
    // bind to it (lmap_sgemm says why).
    println!("cargo:rustc-link-arg=-Wl,--undefined=sgemm_,--export-dynamic-symbol=sgemm_");
}
