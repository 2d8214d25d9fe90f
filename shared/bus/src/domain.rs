//! The iceoryx2 domain of this user, and the nodes of the runs in it.
//!
//! **Private shared memory.** Every NF-SLAM process of a user joins the same iceoryx2 domain: its
//! resources live in a directory only that user can enter (`$NFSLAM_IPC_DIR`, else
//! `$XDG_RUNTIME_DIR/nfslam`, else `/tmp/nfslam-<uid>`; created with mode 0700 and refused when
//! another user owns it or it is open to others), and its shared-memory objects in `/dev/shm`
//! are named `nfslam<uid>_*` and created with mode 0600 (iceoryx2's default; the one segment
//! iceoryx2 creates world-writable, its node counter, is made owner-only in
//! `vendor/iceoryx2`, see `NFSLAM-PATCH.md`). Another user can neither map a run's frames nor
//! open its services to publish, and two users' runs never meet.
//!
//! **Runs.** A node is named `<run prefix>/<role>`, so the nodes of one run can be told apart
//! from every other run's: dead-node cleanup is scoped to a run (a test or a run never removes
//! another run's resources, which another run's recorder may still be draining), and the
//! launcher refuses a prefix that a living run uses.

use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;

/// Environment variable naming the private directory of the domain (default: see the module).
pub const IPC_DIR_ENV: &str = "NFSLAM_IPC_DIR";

/// iceoryx2 service flavour used everywhere: inter-process, shared memory.
pub(crate) type Ipc = ipc::Service;

struct Domain {
    dir: PathBuf,
    config: Config,
}

static DOMAIN: OnceLock<Result<Domain, String>> = OnceLock::new();

fn uid() -> u32 {
    nix::unistd::getuid().as_raw()
}

/// Creates (mode 0700) or checks the private directory: it must belong to this user and be
/// closed to group and others.
fn private_dir(dir: &Path) -> Result<(), String> {
    match std::fs::create_dir_all(dir) {
        Ok(()) => {}
        Err(e) => return Err(format!("cannot create {}: {e}", dir.display())),
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    if !meta.is_dir() {
        return Err(format!("{} is not a directory", dir.display()));
    }
    if meta.uid() != uid() {
        return Err(format!(
            "{} belongs to uid {}, not to this user (uid {}): refusing to share memory through it",
            dir.display(),
            meta.uid(),
            uid()
        ));
    }
    if meta.mode() & 0o077 != 0 {
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
            .map_err(|e| format!("cannot make {} private: {e}", dir.display()))?;
    }
    Ok(())
}

fn default_dir() -> PathBuf {
    if let Some(d) = std::env::var_os(IPC_DIR_ENV) {
        return PathBuf::from(d);
    }
    if let Some(run) = std::env::var_os("XDG_RUNTIME_DIR") {
        let run = PathBuf::from(run);
        if std::fs::metadata(&run).is_ok_and(|m| m.is_dir() && m.uid() == uid()) {
            return run.join("nfslam");
        }
    }
    std::env::temp_dir().join(format!("nfslam-{}", uid()))
}

fn make_domain() -> Result<Domain, String> {
    set_log_level_from_env_or(LogLevel::Error);
    let dir = default_dir();
    private_dir(&dir)?;
    let root = dir.join("iceoryx2");
    private_dir(&root)?;
    let mut config = Config::global_config().clone();
    let mut root_bytes = root.as_os_str().as_encoded_bytes().to_vec();
    root_bytes.push(b'/');
    let path = iceoryx2::prelude::Path::new(&root_bytes).map_err(|e| {
        format!(
            "{}: not usable as an iceoryx2 root path: {e:?}",
            root.display()
        )
    })?;
    config.global.set_root_path(&path);
    config.global.prefix = FileName::new(format!("nfslam{}_", uid()).as_bytes())
        .map_err(|e| format!("shared-memory prefix: {e:?}"))?;
    // Cleanup is scoped to runs (see the module); iceoryx2's own sweeps would remove the
    // resources of every dead node of the domain whenever any node is created or dropped.
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    Ok(Domain { dir, config })
}

fn domain() -> Result<&'static Domain, String> {
    DOMAIN
        .get_or_init(make_domain)
        .as_ref()
        .map_err(Clone::clone)
}

/// The iceoryx2 configuration of this user's domain.
pub(crate) fn config() -> Result<&'static Config, String> {
    domain().map(|d| &d.config)
}

/// The private directory of this user's domain (binary schemas are written there too).
pub fn ipc_dir() -> Result<&'static Path, String> {
    domain().map(|d| d.dir.as_path())
}

/// The iceoryx2 node name of role `role` in the run `prefix`.
pub(crate) fn node_name(prefix: &str, role: &str) -> String {
    format!("{prefix}/{role}")
}

/// The run a node belongs to (its name up to the last `/`), or the whole name.
fn run_of(name: &str) -> &str {
    name.rsplit_once('/').map_or(name, |(run, _)| run)
}

/// One node of the domain.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeInfo {
    /// Node name (`<run prefix>/<role>`).
    pub name: String,
    /// Process id of its owner.
    pub pid: i32,
    /// Whether its process is alive.
    pub alive: bool,
}

/// Every node of the domain whose state could be read.
pub fn nodes() -> Vec<NodeInfo> {
    let Ok(config) = config() else {
        return Vec::new();
    };
    set_log_level_from_env_or(LogLevel::Error);
    let mut out = Vec::new();
    let _ = Node::<Ipc>::list(config, |state| {
        let (view, alive) = match &state {
            NodeState::Alive(v) => (v.details().clone(), true),
            NodeState::Dead(v) => (v.details().clone(), false),
            _ => return CallbackProgression::Continue,
        };
        let (name, pid) = view.map_or((String::new(), -1), |d| {
            (d.name().as_str().to_string(), d.process_id().value())
        });
        out.push(NodeInfo { name, pid, alive });
        CallbackProgression::Continue
    });
    out.sort_by(|a, b| (&a.name, a.pid).cmp(&(&b.name, b.pid)));
    out
}

/// Whether a living process has joined the run `prefix`.
pub fn run_is_alive(prefix: &str) -> bool {
    nodes().iter().any(|n| n.alive && run_of(&n.name) == prefix)
}

/// Removes the resources of the dead nodes `select` picks; returns the names removed and the
/// number that could not be removed.
fn cleanup(select: impl Fn(&str, &BTreeMap<String, bool>) -> bool) -> (Vec<String>, u64) {
    let Ok(config) = config() else {
        return (Vec::new(), 0);
    };
    set_log_level_from_env_or(LogLevel::Error);
    // Runs with at least one living node.
    let mut alive_runs: BTreeMap<String, bool> = BTreeMap::new();
    for n in nodes() {
        let e = alive_runs.entry(run_of(&n.name).to_string()).or_default();
        *e |= n.alive;
    }
    let mut removed = Vec::new();
    let mut failed = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            let name = view
                .details()
                .as_ref()
                .map_or(String::new(), |d| d.name().as_str().to_string());
            if select(&name, &alive_runs) {
                match view.blocking_remove_stale_resources(Duration::from_secs(1)) {
                    Ok(()) => removed.push(name),
                    Err(_) => failed += 1,
                }
            }
        }
        CallbackProgression::Continue
    });
    removed.sort();
    (removed, failed)
}

/// Removes the resources of the dead nodes of the run `prefix` (a reader or writer of the run
/// that was killed). Returns the names of the nodes removed and the number that could not be.
pub fn cleanup_dead_nodes_of(prefix: &str) -> (Vec<String>, u64) {
    cleanup(|name, _| run_of(name) == prefix)
}

/// Removes the resources of every dead run of this user: runs none of whose processes is
/// alive (e.g. a run whose processes were all `kill -9`ed). The runs still going are left
/// alone, even their dead nodes: their own launchers handle them.
pub fn cleanup_dead_runs() -> (Vec<String>, u64) {
    cleanup(|name, alive| !alive.get(run_of(name)).copied().unwrap_or(false))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn node_names_carry_their_run() {
        assert_eq!(run_of(&node_name("nfslam-a-1", "recorder")), "nfslam-a-1");
        assert_eq!(run_of("x/y/z"), "x/y");
        assert_eq!(run_of("plain"), "plain");
    }

    #[test]
    fn the_domain_directory_is_private() {
        let dir = ipc_dir().unwrap();
        let meta = std::fs::metadata(dir).unwrap();
        assert_eq!(meta.uid(), uid());
        assert_eq!(
            meta.mode() & 0o077,
            0,
            "{} is open to others",
            dir.display()
        );
    }
}
