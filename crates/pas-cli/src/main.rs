//! `pas-cli` entry point.

fn main() {
    eprintln!("pas-cli: not built yet");
    std::process::exit(2);
}
