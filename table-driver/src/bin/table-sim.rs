fn main() {
    eprintln!("table-sim: not built yet");
    std::process::exit(2);
}
