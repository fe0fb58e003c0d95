//! `hp-fuzz-seeds <dir>`: write the built-in seeds of every target into `<dir>/<target>/`
//! (scripts/fuzz.sh adds the real files of oracle-data and the test data beside them).

use std::process::ExitCode;

fn main() -> ExitCode {
    let Some(dir) = std::env::args_os().nth(1).map(std::path::PathBuf::from) else {
        eprintln!("usage: hp-fuzz-seeds <dir>");
        return ExitCode::from(1);
    };
    for t in hp_fuzz::Target::ALL {
        let d = dir.join(t.name());
        for (name, bytes) in hp_fuzz::builtin_seeds(t) {
            if let Err(e) =
                std::fs::create_dir_all(&d).and_then(|_| std::fs::write(d.join(&name), &bytes))
            {
                eprintln!("hp-fuzz-seeds: {}: {e}", d.join(&name).display());
                return ExitCode::from(2);
            }
        }
    }
    ExitCode::SUCCESS
}
