//! Man pages and shell completions, generated from a binary's clap
//! definition: the same text as its `--help`, so the manual cannot drift
//! from the options. Each binary reaches this through a hidden option
//! (`tbac manual --out DIR`, `tbacd --manual DIR`, `tbac-sim --manual DIR`).

use clap::Command;
use clap_complete::Shell;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Why the manual could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ManualError {
    /// A file or the directory could not be written.
    #[error("cannot write {}: {error}", path.display())]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
}

/// The shells completions are written for.
pub const SHELLS: [Shell; 3] = [Shell::Bash, Shell::Zsh, Shell::Fish];

/// Renders the man page of `cmd` in `section` ("1" for user commands,
/// "8" for daemons) to `out`. A command with subcommands gets one page
/// with a COMMANDS section holding each subcommand's synopsis and options
/// (a page per subcommand would be named like another binary: `tbac sim`
/// and `tbac-sim`).
///
/// # Errors
/// When `out` fails.
pub fn render_man(cmd: Command, section: &str, out: &mut dyn Write) -> std::io::Result<()> {
    let mut cmd = cmd.disable_help_subcommand(true);
    cmd.build();
    let subcommands: Vec<Command> = cmd
        .get_subcommands()
        .filter(|s| !s.is_hide_set())
        .cloned()
        .collect();
    let man = clap_mangen::Man::new(cmd.clone()).section(section);
    if subcommands.is_empty() {
        return man.render(out);
    }
    man.render_title(out)?;
    man.render_name_section(out)?;
    man.render_synopsis_section(out)?;
    man.render_description_section(out)?;
    man.render_options_section(out)?;
    writeln!(out, ".SH COMMANDS")?;
    for mut sub in subcommands {
        let usage = sub.render_usage().to_string();
        let usage = usage.trim_start_matches("Usage:").trim();
        writeln!(out, ".SS \\fB{}\\fR", roff_text(usage))?;
        if let Some(about) = sub.get_long_about().or_else(|| sub.get_about()) {
            writeln!(out, "{}", roff_text(&about.to_string()))?;
        }
        for arg in sub.get_arguments().filter(|a| !a.is_hide_set()) {
            let name = match (arg.get_long(), arg.get_short()) {
                (Some(long), Some(short)) => format!("\\-{short}, \\-\\-{long}"),
                (Some(long), None) => format!("\\-\\-{long}"),
                (None, Some(short)) => format!("\\-{short}"),
                (None, None) => String::new(),
            };
            let takes_value = arg.get_num_args().is_some_and(|n| n.takes_values());
            let value = arg
                .get_value_names()
                .and_then(|v| v.first())
                .map_or_else(|| arg.get_id().as_str().to_uppercase(), ToString::to_string);
            let head = match (name.is_empty(), takes_value) {
                (true, _) => format!("<{}>", roff_text(&value)),
                (false, true) => format!("\\fB{name}\\fR <{}>", roff_text(&value)),
                (false, false) => format!("\\fB{name}\\fR"),
            };
            writeln!(out, ".TP\n{head}")?;
            let mut help = arg
                .get_long_help()
                .or_else(|| arg.get_help())
                .map(ToString::to_string)
                .unwrap_or_default();
            let defaults: Vec<String> = arg
                .get_default_values()
                .iter()
                .map(|d| d.to_string_lossy().into_owned())
                .collect();
            if takes_value && !defaults.is_empty() {
                help.push_str(&format!(" [default: {}]", defaults.join(",")));
            }
            writeln!(out, "{}", roff_text(help.trim()))?;
        }
    }
    man.render_version_section(out)
}

/// `text` as roff body text: backslashes and dashes escaped, no line
/// starting with a control character.
fn roff_text(text: &str) -> String {
    text.lines()
        .map(|line| {
            let line = line.trim().replace('\\', "\\e").replace('-', "\\-");
            if line.starts_with('.') || line.starts_with('\'') {
                format!("\\&{line}")
            } else {
                line
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Writes the completion script of `cmd` for `shell` to `out`.
pub fn render_completion(cmd: &mut Command, shell: Shell, out: &mut dyn Write) {
    let name = cmd.get_name().to_owned();
    clap_complete::generate(shell, cmd, name, out);
}

/// The file name a shell's completion script of `name` is written to:
/// `name.bash`, `_name` (zsh), `name.fish`.
#[must_use]
pub fn completion_file(shell: Shell, name: &str) -> String {
    match shell {
        Shell::Zsh => format!("_{name}"),
        Shell::Fish => format!("{name}.fish"),
        Shell::Elvish => format!("{name}.elv"),
        Shell::PowerShell => format!("_{name}.ps1"),
        _ => format!("{name}.bash"),
    }
}

fn write_file(
    path: PathBuf,
    body: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<PathBuf, ManualError> {
    let fail = |error| ManualError::Write {
        path: path.clone(),
        error,
    };
    let mut file = std::io::BufWriter::new(std::fs::File::create(&path).map_err(fail)?);
    body(&mut file).map_err(fail)?;
    file.flush().map_err(fail)?;
    Ok(path)
}

/// Writes into `dir` (created if missing) the man page of `cmd` in
/// `section` (`NAME.SECTION`) and its bash, zsh and fish completions
/// (`NAME.bash`, `_NAME`, `NAME.fish`). Returns the files written.
///
/// # Errors
/// When the directory or a file cannot be written.
pub fn write_all(cmd: Command, section: &str, dir: &Path) -> Result<Vec<PathBuf>, ManualError> {
    std::fs::create_dir_all(dir).map_err(|error| ManualError::Write {
        path: dir.to_owned(),
        error,
    })?;
    let mut cmd = cmd;
    cmd.build();
    let name = cmd.get_name().to_owned();
    let page = dir.join(format!("{name}.{section}"));
    let mut written = vec![write_file(page, |w| render_man(cmd.clone(), section, w))?];
    for shell in SHELLS {
        let path = dir.join(completion_file(shell, &name));
        written.push(write_file(path, |w| {
            render_completion(&mut cmd, shell, w);
            Ok(())
        })?);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Arg, ArgAction};

    fn example() -> Command {
        Command::new("ex")
            .version("1.0")
            .about("An example")
            .arg(Arg::new("out").long("out").help("Where"))
            .subcommand(
                Command::new("run")
                    .about("Runs")
                    .arg(Arg::new("fast").long("fast").help("Quickly-ish")),
            )
            .subcommand(Command::new("secret").hide(true))
            .arg(
                Arg::new("manual")
                    .long("manual")
                    .hide(true)
                    .action(ArgAction::Set),
            )
    }

    #[test]
    fn writes_a_page_per_visible_command_and_three_completions() {
        let dir = tempfile::tempdir().unwrap();
        let files = write_all(example(), "8", dir.path()).unwrap();
        let mut names: Vec<String> = files
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["_ex", "ex.8", "ex.bash", "ex.fish"]);
        let page = std::fs::read_to_string(dir.path().join("ex.8")).unwrap();
        assert!(page.contains(".TH ex 8"), "{page}");
        assert!(page.contains("\\-\\-out"), "{page}");
        assert!(page.contains(".SH COMMANDS"), "{page}");
        assert!(page.contains("\\-\\-fast"), "{page}");
        assert!(page.contains("Quickly\\-ish"), "{page}");
        assert!(!page.contains("secret"), "hidden commands stay out: {page}");
        assert!(!page.contains("manual"), "hidden options stay out: {page}");
        let bash = std::fs::read_to_string(dir.path().join("ex.bash")).unwrap();
        assert!(bash.contains("complete"), "{bash}");
    }

    #[test]
    fn an_unwritable_directory_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("file");
        std::fs::write(&file, "").unwrap();
        let e = write_all(example(), "1", &file.join("sub")).unwrap_err();
        assert!(e.to_string().contains("sub"), "{e}");
    }
}
