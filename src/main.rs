//! The `riskcert` binary: everything lives in the library; see `riskcert --help`.

fn main() -> std::process::ExitCode {
    riskcert::cli::main()
}
