//! Links against the libtorch named by `LIBTORCH` (scripts/libtorch.sh installs one) and gives
//! every binary and test of this crate an rpath to it, so they run without LD_LIBRARY_PATH.

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}/lib");
    }
}
