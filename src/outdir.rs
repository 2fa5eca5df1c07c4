//! Output directories: where a command's results go, and who may write there.
//!
//! [`resolve`] turns an `--out` path into the directory that will be written, before anything is
//! simulated: a path must end in a directory name (not `/`, `.` or `..`), a symbolic link to a
//! directory is followed (the link stays, its directory is written), a dangling link or a link to
//! a file is refused. [`DirLock`] is the one lock of a directory, held by every writer of it
//! (`run`, `batch`, `sweep`, `merge`, and the Python functions that write): an OS lock on the file
//! `.distcbf-lock-NAME` beside the directory, released when the process ends however it ends, the
//! file holding who took it. [`StagedDir`] is a run's directory, written beside its target and
//! swapped in whole.
//!
//! Invariant: a writer holds the lock of its directory for as long as it writes there, and refuses
//! a directory inside one whose lock another process holds; so no writer tidies, replaces or
//! deletes what another live writer is writing.

use crate::error::{Error, Result};
use crate::output::TEMP_PREFIX;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

fn write_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Write {
        path: path.to_path_buf(),
        why: e.to_string(),
    }
}

fn refuse(option: &str, why: String) -> Error {
    Error::BadOption {
        option: option.to_string(),
        why,
    }
}

/// The directory that `path` (given as `option`) names, absolute, nothing created: the
/// parent resolved through its links, the last component followed where it is a link to a
/// directory. Refused (naming `option`) where `path` does not end in a directory name, is a
/// dangling link or a link to anything but a directory, or is a file.
pub fn resolve(path: &Path, option: &str) -> Result<PathBuf> {
    let shown = path.display();
    let name = path
        .file_name()
        .filter(|_| !path.as_os_str().is_empty())
        .ok_or_else(|| {
            refuse(
                option,
                format!(
                    "`{shown}` does not end in a directory name; give the directory the results \
                     go into, such as out/NAME"
                ),
            )
        })?;
    // `a/b/.` names `a/b`: the name and its parent come from the components, not the text.
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let here = parent.join(name);
    if let Ok(meta) = std::fs::symlink_metadata(&here) {
        if meta.file_type().is_symlink() {
            return match std::fs::metadata(&here) {
                Ok(m) if m.is_dir() => {
                    std::fs::canonicalize(&here).map_err(|e| write_err(&here, e))
                }
                Ok(_) => Err(refuse(
                    option,
                    format!("`{shown}` is a link to a file, not to a directory"),
                )),
                Err(_) => Err(refuse(
                    option,
                    format!(
                        "`{shown}` is a dangling symbolic link (to `{}`); remove it or point it \
                         at a directory",
                        std::fs::read_link(&here)
                            .map(|t| t.display().to_string())
                            .unwrap_or_default()
                    ),
                )),
            };
        }
        if !meta.is_dir() {
            return Err(refuse(
                option,
                format!("`{shown}` exists and is not a directory"),
            ));
        }
    }
    Ok(absolute(&parent, path, option)?.join(name))
}

/// `path` made absolute without creating anything (a refused writer must leave no trace): its
/// longest existing ancestor resolved through its links, the names below it appended. A `..`
/// below a directory that does not exist cannot be resolved without creating it: refused,
/// naming `option` and the `given` path.
fn absolute(path: &Path, given: &Path, option: &str) -> Result<PathBuf> {
    let mut existing = path.to_path_buf();
    let mut rest = Vec::new();
    while !existing.exists() {
        match (existing.file_name(), existing.parent()) {
            (Some(n), Some(p)) => {
                rest.push(n.to_os_string());
                existing = if p.as_os_str().is_empty() {
                    PathBuf::from(".")
                } else {
                    p.to_path_buf()
                };
            }
            // A `..` or `.` end below a missing directory, or a root that is not there.
            _ => {
                return Err(refuse(
                    option,
                    format!(
                        "`{}` goes up (`..`) out of `{}`, which does not exist; give a path \
                         without `..` below a missing directory",
                        given.display(),
                        path.ancestors()
                            .filter(|a| !a.as_os_str().is_empty() && !a.exists())
                            .last()
                            .unwrap_or(path)
                            .display()
                    ),
                ));
            }
        }
    }
    let mut out = std::fs::canonicalize(&existing).map_err(|e| write_err(&existing, e))?;
    for n in rest.into_iter().rev() {
        out.push(n);
    }
    Ok(out)
}

/// How a lock file's name begins.
const LOCK_PREFIX: &str = ".distcbf-lock-";

/// The lock file of `dir`: `.distcbf-lock-NAME` in its parent.
fn lock_path(dir: &Path) -> Option<PathBuf> {
    Some(dir.parent()?.join(format!(
        "{LOCK_PREFIX}{}",
        dir.file_name()?.to_string_lossy()
    )))
}

/// Who holds a lock, as its file says: `pid P: COMMAND`.
fn holder(file: &mut std::fs::File) -> String {
    let mut text = String::new();
    let _ = file.rewind().and_then(|_| file.read_to_string(&mut text));
    let text = text.trim();
    if text.is_empty() {
        "another distcbf process".into()
    } else {
        format!("distcbf {text}")
    }
}

/// Whether a lock file's text names this process.
fn ours(text: &str) -> bool {
    text.strip_prefix("pid ")
        .and_then(|t| t.split(':').next())
        .and_then(|p| p.trim().parse::<u32>().ok())
        == Some(std::process::id())
}

/// The lock file at `path`, open, where a process holds it (`None` where it is free or absent).
fn held(path: &Path) -> Option<std::fs::File> {
    let file = std::fs::OpenOptions::new().read(true).open(path).ok()?;
    match file.try_lock_shared() {
        Ok(()) => {
            let _ = file.unlock();
            None
        }
        Err(_) => Some(file),
    }
}

/// Who holds the lock of `dir` other than this process, if anyone (`None` also where it has no
/// lock file).
pub fn held_by_other(dir: &Path) -> Option<String> {
    let mut file = held(&lock_path(dir)?)?;
    let mut text = String::new();
    let _ = file.read_to_string(&mut text);
    (!ours(text.trim())).then(|| holder(&mut file))
}

/// The first directory above `dir` that another process is writing, refused as `option`.
fn check_above(dir: &Path, option: &str) -> Result<()> {
    for above in dir.ancestors().skip(1) {
        if let Some(who) = held_by_other(above) {
            return Err(refuse(
                option,
                format!(
                    "{} lies inside {}, which {who} is writing; wait for it to finish or write \
                     elsewhere",
                    dir.display(),
                    above.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Refuses (naming `option`) a file `path` to be written where another process is writing its
/// directory or one above it: the file would appear among that writer's results, and a run
/// would not replace its directory over it. Nothing is created.
pub fn check_file_free(path: &Path, option: &str) -> Result<()> {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let Some(name) = path.file_name() else {
        return Ok(());
    };
    check_above(&absolute(parent, path, option)?.join(name), option)
}

/// The lock of one output directory, held until dropped.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

impl DirLock {
    /// Takes the lock of `dir` (a path from [`resolve`]) for the writer given as `option`, after
    /// checking that no directory above it is being written by another process. Refused, naming
    /// who holds it, where another process writes `dir` or a directory it lies in.
    pub fn take(dir: &Path, option: &str) -> Result<DirLock> {
        // Checked before anything is created, so that a refused writer leaves no trace, and again
        // once the lock is held: a writer of a directory above that took its lock in between
        // either saw this lock (and refused) or is seen here. What a writer refused at the second
        // check leaves (its lock file, free, and the directories made for it) is a trace that a
        // run's commit may replace.
        check_above(dir, option)?;
        let path = lock_path(dir).ok_or_else(|| {
            refuse(
                option,
                format!("{} does not end in a directory name", dir.display()),
            )
        })?;
        let parent = path.parent().expect("a lock file lies in a directory");
        std::fs::create_dir_all(parent).map_err(|e| write_err(parent, e))?;
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(|e| write_err(&path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(refuse(
                    option,
                    format!(
                        "{} is being written by {}; wait for it to finish or write elsewhere",
                        dir.display(),
                        holder(&mut file)
                    ),
                ));
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(write_err(&path, e)),
        }
        let command: Vec<String> = std::env::args().collect();
        let text = format!("pid {}: {}\n", std::process::id(), command.join(" "));
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| file.write_all(text.as_bytes()))
            .map_err(|e| write_err(&path, e))?;
        check_above(dir, option)?;
        Ok(DirLock { _file: file })
    }
}

/// A reader's hold on a directory (the shards a merge reads), held until dropped: a shared lock
/// that keeps writers out while the files are read, so that the reader sees one committed state.
#[derive(Debug)]
pub struct ReadLock {
    _file: Option<std::fs::File>,
}

impl ReadLock {
    /// Holds `dir` for reading; refused, naming who holds it, where another process writes `dir`
    /// or a directory it lies in.
    pub fn take(dir: &Path, option: &str) -> Result<ReadLock> {
        for d in dir.ancestors() {
            if let Some(who) = held_by_other(d) {
                return Err(refuse(
                    option,
                    format!(
                        "{} is being written by {who}; merge it once that has finished",
                        d.display()
                    ),
                ));
            }
        }
        // A directory never written by this program has no lock file to hold.
        let mut file = lock_path(dir).and_then(|p| std::fs::File::open(p).ok());
        if let Some(f) = &mut file
            && f.try_lock_shared().is_err()
        {
            let mut text = String::new();
            let _ = f.read_to_string(&mut text);
            if ours(text.trim()) {
                // This process writes it (a merge into one of its inputs, refused by the merge).
                return Ok(ReadLock { _file: None });
            }
            return Err(refuse(
                option,
                format!(
                    "{} began to be written while it was being read; merge it once that has \
                     finished",
                    dir.display()
                ),
            ));
        }
        Ok(ReadLock { _file: file })
    }
}

/// Every file a run writes into its directory: a directory holding anything else is not
/// replaced by [`StagedDir::commit`].
pub const RUN_FILES: [&str; 11] = [
    "metrics.json",
    "trajectory.csv",
    "graph.csv",
    "edges.csv",
    "scenario.toml",
    "trajectories.png",
    "trajectories.svg",
    "connectivity.png",
    "connectivity.svg",
    "trajectories.gif",
    "trajectories.html",
];

/// How long a lock found inside a directory being taken may take to be let go: the time a writer
/// that took it needs for its second check above ([`DirLock::take`]). Two writers that take their
/// locks at the same moment, one inside the other's directory, then end with the outer one
/// writing and the inner one refused, rather than both refused.
const SECOND_CHECK: std::time::Duration = std::time::Duration::from_millis(100);

/// Waits until the lock file at `path` is free, or [`SECOND_CHECK`] has passed.
fn wait_for_second_check(path: &Path) {
    let start = std::time::Instant::now();
    while held(path).is_some() && start.elapsed() < SECOND_CHECK {
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// Whether `path` is all that a writer refused after taking its lock left (see
/// [`DirLock::take`]): a lock file that no process holds, or a directory holding such traces
/// and nothing else.
fn is_trace(path: &Path) -> bool {
    let Ok(meta) = std::fs::symlink_metadata(path) else {
        return false;
    };
    if meta.is_file() {
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        return name.starts_with(LOCK_PREFIX) && held(path).is_none();
    }
    meta.is_dir()
        && std::fs::read_dir(path).is_ok_and(|entries| {
            let mut entries = entries.flatten().peekable();
            entries.peek().is_some() && entries.all(|e| is_trace(&e.path()))
        })
}

/// The entries of `dir` that a run does not write, traces of refused writers aside (none where
/// `dir` does not exist).
fn foreign_files(dir: &Path) -> Result<Vec<String>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    // The locks held here are given their writers' second check first, and the directory read
    // again after: a writer inside that finished meanwhile has left its files.
    let entries = std::fs::read_dir(dir).map_err(|e| write_err(dir, e))?;
    for e in entries.flatten() {
        if e.file_name().to_string_lossy().starts_with(LOCK_PREFIX) {
            wait_for_second_check(&e.path());
        }
    }
    let entries = std::fs::read_dir(dir).map_err(|e| write_err(dir, e))?;
    Ok(entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !RUN_FILES.contains(&n.as_str()) && !n.starts_with(TEMP_PREFIX))
        .filter(|n| !is_trace(&dir.join(n)))
        .collect())
}

fn list(names: &[String]) -> String {
    match names {
        [] => String::new(),
        [one] => one.clone(),
        [first, ..] => format!("{first}, …"),
    }
}

/// A run's output directory being written: the files go into a fresh staging directory beside
/// it, and [`StagedDir::commit`] swaps it in whole, so a failed or killed run leaves the previous
/// contents of the directory exactly as they were. The directory's [`DirLock`] is held from
/// [`StagedDir::new`] to the end.
///
/// How the swap works: the old directory is renamed to `.distcbf-old-NAME`, the staging
/// directory to NAME, and the old one removed. A run killed between the two renames leaves the
/// old contents under `.distcbf-old-NAME`; the next run into NAME puts them back before it
/// starts, and removes any staging directory (`.distcbf-tmp-NAME-*`) a killed run left.
#[derive(Debug)]
pub struct StagedDir {
    target: PathBuf,
    staging: Option<PathBuf>,
    _lock: DirLock,
}

impl StagedDir {
    /// Resolves `target` (`--out`), takes its lock, tidies what a killed run left, checks that
    /// `target` holds nothing but a run's files, and creates the staging directory.
    pub fn new(target: &Path) -> Result<StagedDir> {
        let target = resolve(target, "--out")?;
        let lock = DirLock::take(&target, "--out")?;
        let name = target
            .file_name()
            .expect("resolve gives a named directory")
            .to_string_lossy()
            .into_owned();
        let parent = target
            .parent()
            .expect("resolve gives an absolute path")
            .to_path_buf();
        let old = parent.join(format!(".distcbf-old-{name}"));
        if old.is_dir() && !target.exists() {
            std::fs::rename(&old, &target).map_err(|e| write_err(&old, e))?;
        }
        // Under the lock, a staging directory of this name is one a killed run left.
        let stale = format!(".distcbf-tmp-{name}-");
        if let Ok(entries) = std::fs::read_dir(&parent) {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&stale) {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let foreign = foreign_files(&target)?;
        // A writer inside: its lock file lies here.
        for name in &foreign {
            if let Some(inner) = name.strip_prefix(LOCK_PREFIX)
                && let Some(who) = held_by_other(&target.join(inner))
            {
                return Err(refuse(
                    "--out",
                    format!(
                        "{} is being written by {who}, and a run replaces its directory whole; \
                         wait for it to finish or write elsewhere",
                        target.join(inner).display()
                    ),
                ));
            }
        }
        if !foreign.is_empty() {
            return Err(refuse(
                "--out",
                format!(
                    "{} holds files a run does not write ({}); a run replaces its directory \
                     whole, so give it a new or empty one",
                    target.display(),
                    list(&foreign)
                ),
            ));
        }
        let staging = tempfile::Builder::new()
            .prefix(&stale)
            .tempdir_in(&parent)
            .map_err(|e| write_err(&parent, e))?
            .keep();
        Ok(StagedDir {
            target,
            staging: Some(staging),
            _lock: lock,
        })
    }

    /// Where to write the run's files.
    pub fn path(&self) -> &Path {
        self.staging.as_deref().expect("not committed yet")
    }

    /// Puts the staging directory in the target's place, replacing what was there — unless the
    /// target gained files a run does not write while this one ran (written by a program that
    /// does not take the lock), which are never deleted: then the run fails and writes nothing.
    pub fn commit(mut self) -> Result<()> {
        let foreign = foreign_files(&self.target)?;
        if !foreign.is_empty() {
            return Err(write_err(
                &self.target,
                format!(
                    "it gained files a run does not write while this run was writing it ({}); \
                     they are left as they are and this run's results are not written",
                    list(&foreign)
                ),
            ));
        }
        let staging = self.staging.take().expect("not committed yet");
        let name = self
            .target
            .file_name()
            .expect("checked in new")
            .to_string_lossy();
        let parent = staging.parent().expect("beside the target").to_path_buf();
        let old = parent.join(format!(".distcbf-old-{name}"));
        if self.target.exists() {
            let _ = std::fs::remove_dir_all(&old);
            std::fs::rename(&self.target, &old).map_err(|e| write_err(&self.target, e))?;
        }
        std::fs::rename(&staging, &self.target).map_err(|e| write_err(&self.target, e))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    }
}

impl Drop for StagedDir {
    /// A run that did not commit leaves nothing: its staging directory goes.
    fn drop(&mut self) {
        if let Some(s) = self.staging.take() {
            let _ = std::fs::remove_dir_all(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_that_name_no_directory_are_refused() {
        for p in ["/", ".", "..", "a/..", ""] {
            let e = resolve(Path::new(p), "--out").unwrap_err().to_string();
            assert!(e.starts_with("option --out: "), "{p}: {e}");
        }
    }

    #[test]
    fn a_trailing_dot_names_the_directory_itself() {
        let d = tempfile::tempdir().unwrap();
        let got = resolve(&d.path().join("sub/."), "--out").unwrap();
        assert_eq!(got, std::fs::canonicalize(d.path()).unwrap().join("sub"));
    }

    #[test]
    fn links_are_followed_to_directories_and_refused_otherwise() {
        let d = tempfile::tempdir().unwrap();
        let real = d.path().join("real");
        std::fs::create_dir(&real).unwrap();
        std::os::unix::fs::symlink(&real, d.path().join("link")).unwrap();
        std::os::unix::fs::symlink(d.path().join("gone"), d.path().join("dangling")).unwrap();
        std::fs::write(d.path().join("file"), "x").unwrap();
        std::os::unix::fs::symlink(d.path().join("file"), d.path().join("to-file")).unwrap();
        assert_eq!(
            resolve(&d.path().join("link"), "--out").unwrap(),
            std::fs::canonicalize(&real).unwrap()
        );
        for (p, why) in [
            ("dangling", "dangling"),
            ("to-file", "link to a file"),
            ("file", "not a directory"),
        ] {
            let e = resolve(&d.path().join(p), "--out").unwrap_err().to_string();
            assert!(e.contains(why), "{p}: {e}");
        }
    }

    #[test]
    fn a_lock_names_its_holder_and_its_own_process_passes_inside_it() {
        let d = tempfile::tempdir().unwrap();
        let dir = resolve(&d.path().join("x"), "--out").unwrap();
        let lock = DirLock::take(&dir, "--out").unwrap();
        let text = std::fs::read_to_string(lock_path(&dir).unwrap()).unwrap();
        assert!(ours(text.trim()), "{text}");
        // This process may write inside its own directory (a sweep's cells).
        let inner = resolve(&dir.join("cells").join("c"), "--out").unwrap();
        DirLock::take(&inner, "--out").unwrap();
        // A second writer of the same directory is refused.
        let e = DirLock::take(&dir, "--out").unwrap_err().to_string();
        assert!(e.contains("is being written by distcbf pid"), "{e}");
        drop(lock);
        DirLock::take(&dir, "--out").unwrap();
    }

    #[test]
    fn a_run_replaces_what_refused_writers_left_but_not_a_live_writer_inside() {
        let d = tempfile::tempdir().unwrap();
        let x = resolve(&d.path().join("x"), "--out").unwrap();
        std::fs::create_dir_all(x.join("a/b")).unwrap();
        // Free lock files, one in a directory made for it: what a writer refused after taking its
        // lock leaves.
        std::fs::write(x.join(".distcbf-lock-sub"), "pid 1: distcbf run\n").unwrap();
        std::fs::write(x.join("a/b/.distcbf-lock-c"), "").unwrap();
        assert!(foreign_files(&x).unwrap().is_empty());
        // A lock that is held is a live writer, and an empty directory is not a trace.
        let live = DirLock::take(&x.join("sub"), "--out").unwrap();
        assert_eq!(foreign_files(&x).unwrap(), [".distcbf-lock-sub"]);
        drop(live);
        std::fs::create_dir(x.join("empty")).unwrap();
        assert_eq!(foreign_files(&x).unwrap(), ["empty"]);
        std::fs::remove_dir(x.join("empty")).unwrap();
        let staged = StagedDir::new(&x).unwrap();
        std::fs::write(staged.path().join("metrics.json"), "{}").unwrap();
        staged.commit().unwrap();
        let names: Vec<_> = std::fs::read_dir(&x)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, ["metrics.json"]);
    }
}
