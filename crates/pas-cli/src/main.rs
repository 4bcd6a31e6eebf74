//! `pas-cli` entry point: everything lives in the library ([`pas_cli::run`]).

fn main() {
    std::process::exit(pas_cli::run(std::env::args_os()));
}
