//! `junction`: the simulator's command line (DESIGN §6).

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
