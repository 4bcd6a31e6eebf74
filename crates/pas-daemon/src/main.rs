//! `pas-daemon` entry point.

fn main() {
    eprintln!("pas-daemon: not built yet");
    std::process::exit(1);
}
