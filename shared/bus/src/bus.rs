//! The per-process bus handle: an iceoryx2 node plus the run prefix.

use crate::activity::Activity;
use crate::domain;
use crate::error::{BusError, ipc};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use nfslam_msgs::TopicInfo;
use std::cell::RefCell;
use std::path::PathBuf;
use std::rc::{Rc, Weak};
use std::sync::Arc;
use std::time::Duration;

pub(crate) use crate::domain::Ipc;
/// The iceoryx2 payload marker of a topic.
pub(crate) type Fb<T> = iceoryx2::prelude::Flatbuffer<T>;
/// The publishers of a process, so that an idle loop can hand their kept messages to readers
/// that joined since their last send (see [`TopicOptions::history`]).
pub(crate) type Registry = Rc<RefCell<Vec<Weak<dyn UpdateConnections>>>>;

/// Lets every living publisher of `reg` connect readers that joined since its last send.
pub(crate) fn update_all(reg: &Registry) {
    reg.borrow_mut().retain(|w| match w.upgrade() {
        Some(p) => {
            let _ = p.update_connections();
            true
        }
        None => false,
    });
}

/// Opened pub/sub service of a topic.
pub(crate) type PubSubService<T> = publish_subscribe::PortFactory<Ipc, Fb<T>, ()>;

/// Largest buffer a reader may ask for (the recorder asks for it; services use less).
pub const MAX_READER_BUFFER: usize = 16;

/// Most messages a publisher keeps for late readers ([`TopicOptions::history`]).
pub const MAX_HISTORY: usize = 16;

/// How often a publisher waiting for a full reader buffer looks for dead readers of its run
/// (and removes them, which ends the wait).
pub const DEAD_READER_CHECK: Duration = Duration::from_millis(100);

/// Attribute key holding the schema version of a topic's service.
const VERSION_KEY: &str = "nfslam.schema_version";
/// Attribute key holding the schema name of a topic's service.
const SCHEMA_KEY: &str = "nfslam.schema";

/// Sizing and backpressure of one topic.
#[derive(Clone, Debug)]
pub struct TopicOptions {
    /// Messages a subscriber can hold before its publisher waits.
    pub subscriber_buffer: usize,
    /// Initial shared-memory size reserved for one message (grows by powers of two).
    pub initial_message_bytes: usize,
    /// How long a publisher waits for a living reader's full buffer before dropping that
    /// reader's copy (counted, never an error); `Duration::MAX`: as long as it takes. A dead
    /// reader (its process gone) is removed from delivery within [`DEAD_READER_CHECK`] of the
    /// publisher finding its buffer full, whatever this says.
    pub delivery_timeout: Duration,
    /// Messages a reader asks for, per publisher, of those the publisher kept from before the
    /// reader joined (every publisher keeps its last [`MAX_HISTORY`]): a restarted service or
    /// recorder takes over what its predecessor may have been sent but not processed.
    pub history: usize,
    /// Maximum subscribers of the topic (recorder, replay, services).
    pub max_subscribers: usize,
    /// Maximum publishers of the topic.
    pub max_publishers: usize,
}

impl TopicOptions {
    /// Defaults sized for the topic: large buffers for image topics.
    pub fn for_topic(info: &TopicInfo) -> Self {
        let initial_message_bytes = match info.name {
            "stereo_frame" => 1 << 20,
            "frame_features" => 1 << 20,
            "map_update" => 1 << 20,
            // A keyframe's features and observations: 15-20 KB on the small sim street.
            "keyframe_update" => 64 << 10,
            // Object messages carry meshes (a fit's marching-cubes mesh at the default
            // resolution is 100-200 KB); a larger one grows the buffer (with a warning).
            "shape_job" | "shape_result" | "object_update" => 256 << 10,
            _ => 16 << 10,
        };
        Self {
            subscriber_buffer: 8,
            initial_message_bytes,
            // Backpressure from a living reader is waited out (the watchdog kills a reader that
            // is stuck); heartbeats are not worth waiting for.
            delivery_timeout: if info.name == "health" {
                Duration::from_secs(1)
            } else {
                Duration::MAX
            },
            history: 0,
            max_subscribers: 8,
            // Every process of a run publishes heartbeats (services, shape workers,
            // launcher tools); data topics have one producer, two during a handover.
            max_publishers: if info.name == "health" { 32 } else { 4 },
        }
    }
}

/// One process's connection to the bus of a run.
pub struct Bus {
    pub(crate) node: Node<Ipc>,
    prefix: String,
    schema_dir: PathBuf,
    incarnation: u64,
    activity: Arc<Activity>,
    publishers: Registry,
    lane: u64,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bus").field("prefix", &self.prefix).finish()
    }
}

impl Bus {
    /// Joins the bus of the run `prefix` as node `node_name` (e.g. `recorder`).
    pub fn new(prefix: &str, node_name: &str) -> Result<Self, BusError> {
        if prefix.is_empty() || prefix.contains(char::is_whitespace) {
            return Err(BusError::InvalidName {
                name: prefix.into(),
                reason: "a run prefix must be non-empty and without spaces".into(),
            });
        }
        let full = domain::node_name(prefix, node_name);
        let name = NodeName::new(&full).map_err(|e| BusError::InvalidName {
            name: full.clone(),
            reason: format!("{e:?}"),
        })?;
        let incarnation = match std::env::var(nfslam_msgs::INCARNATION_ENV) {
            Err(_) => 0,
            Ok(v) => v
                .parse::<u64>()
                .ok()
                .filter(|&k| k < 1 << (64 - nfslam_msgs::INCARNATION_SHIFT))
                .ok_or_else(|| BusError::InvalidName {
                    name: format!("{}={v}", nfslam_msgs::INCARNATION_ENV),
                    reason: "the incarnation must be a small non-negative integer".into(),
                })?,
        };
        set_log_level_from_env_or(LogLevel::Error);
        let config = domain::config().map_err(|reason| BusError::Domain { reason })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| ipc("create node", node_name, e))?;
        let schema_dir = domain::ipc_dir()
            .map_err(|reason| BusError::Domain { reason })?
            .join("schemas");
        Ok(Self {
            node,
            prefix: prefix.to_string(),
            schema_dir,
            incarnation,
            activity: Arc::new(Activity::default()),
            publishers: Registry::default(),
            lane: 0,
        })
    }

    /// Hands the kept messages of this process's idle publishers to readers that joined since
    /// their last send (the bus's waits do it; call it from a loop that waits otherwise).
    pub fn update_connections(&self) {
        update_all(&self.publishers);
    }

    pub(crate) fn registry(&self) -> Registry {
        Rc::clone(&self.publishers)
    }

    /// What this process's main loop is doing (set by the bus operations that wait; read by
    /// the heartbeat).
    pub fn activity(&self) -> &Arc<Activity> {
        &self.activity
    }

    /// Joins like [`Bus::new`] in `lane` (see [`nfslam_msgs::LANE_SHIFT`]): for processes of
    /// one kind that publish on the same topic (shape worker `k` joins in lane `k + 1`).
    pub fn with_lane(prefix: &str, node_name: &str, lane: u64) -> Result<Self, BusError> {
        if lane >= nfslam_msgs::LANES {
            return Err(BusError::InvalidName {
                name: format!("{node_name} lane {lane}"),
                reason: format!("a lane must be below {}", nfslam_msgs::LANES),
            });
        }
        let mut bus = Self::new(prefix, node_name)?;
        bus.lane = lane;
        Ok(bus)
    }

    /// This process's lane (0 unless joined with [`Bus::with_lane`]).
    pub fn lane(&self) -> u64 {
        self.lane
    }

    /// This process's incarnation in the run (0, or the restart count the launcher passed in
    /// `NFSLAM_INCARNATION`); its publishers number messages from
    /// [`nfslam_msgs::first_seq`]`(incarnation, lane)`.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// The run prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Full iceoryx2 service name of a topic in this run.
    pub fn service_name(&self, topic: &str) -> String {
        format!("{}/{}", self.prefix, topic)
    }

    /// Writes (once) the binary schema of a topic and returns its absolute path.
    fn schema_file(&self, info: &TopicInfo) -> Result<FilePath, BusError> {
        let path = self.schema_dir.join(format!(
            "{}-v{}-{:016x}.bfbs",
            info.name,
            info.version,
            nfslam_msgs::fingerprint(info.bfbs)
        ));
        let err = |source| BusError::SchemaFile {
            path: path.clone(),
            source,
        };
        if std::fs::read(&path).ok().as_deref() != Some(info.bfbs) {
            use std::io::Write;
            use std::os::unix::fs::OpenOptionsExt;
            std::fs::create_dir_all(&self.schema_dir).map_err(err)?;
            let tmp = path.with_extension(format!("tmp{}", std::process::id()));
            // Owner-only, like every resource of the domain.
            let mut file = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&tmp)
                .map_err(err)?;
            file.write_all(info.bfbs).map_err(err)?;
            drop(file);
            std::fs::rename(&tmp, &path).map_err(err)?;
        } else {
            // A file an older build wrote with the umask's mode.
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).map_err(err)?.permissions().mode();
            if mode & 0o077 != 0 {
                std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))
                    .map_err(err)?;
            }
        }
        FilePath::new(path.as_os_str().as_encoded_bytes()).map_err(|e| BusError::InvalidName {
            name: path.display().to_string(),
            reason: format!("{e:?}"),
        })
    }

    /// Opens or creates the pub/sub service of a topic, checking its schema version.
    pub(crate) fn pubsub<T: std::fmt::Debug>(
        &self,
        info: &TopicInfo,
        opts: &TopicOptions,
    ) -> Result<PubSubService<T>, BusError> {
        let name = self.service_name(info.name);
        let service_name = ServiceName::new(&name).map_err(|e| BusError::InvalidName {
            name: name.clone(),
            reason: format!("{e:?}"),
        })?;
        let key = |k: &str| AttributeKey::new(k.as_bytes()).expect("static attribute key is valid");
        let value = |v: &str| AttributeValue::new(v.as_bytes()).expect("attribute value is short");
        let version = info.version.to_string();
        let verifier = AttributeVerifier::new()
            .require(&key(VERSION_KEY), &value(&version))
            .and_then(|v| v.require(&key(SCHEMA_KEY), &value(info.schema_name)))
            .map_err(|e| ipc("define attributes", &name, e))?;
        let schema = self.schema_file(info)?;
        let builder = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<Fb<T>>()
            .flatbuffer_schema_path(&schema)
            .enable_safe_overflow(false)
            .subscriber_max_buffer_size(opts.subscriber_buffer.max(MAX_READER_BUFFER))
            .history_size(MAX_HISTORY)
            .max_subscribers(opts.max_subscribers)
            .max_publishers(opts.max_publishers)
            .max_nodes(opts.max_subscribers + opts.max_publishers + 2);
        match builder.open_or_create_with_attributes(&verifier) {
            Ok(s) => Ok(s),
            Err(e) => {
                let detail = format!("{e:?}");
                if detail.contains("IncompatibleAttributes")
                    || detail.contains("IncompatiblePayload")
                    || detail.contains("IncompatibleTypes")
                {
                    Err(BusError::SchemaVersion {
                        topic: info.name.into(),
                        schema: info.schema_name.into(),
                        ours: info.version,
                        detail,
                    })
                } else {
                    Err(ipc("open pub/sub service", &name, e))
                }
            }
        }
    }

    /// Opens or creates the wake-up event service of a topic.
    pub(crate) fn event(&self, info: &TopicInfo) -> Result<event::PortFactory<Ipc>, BusError> {
        self.event_named(&format!("{}/event", self.service_name(info.name)))
    }

    /// Opens or creates the run-wide wake-up event, notified after every publish of the run.
    pub(crate) fn wake_event(&self) -> Result<event::PortFactory<Ipc>, BusError> {
        self.event_named(&format!("{}/wake", self.prefix))
    }

    fn event_named(&self, name: &str) -> Result<event::PortFactory<Ipc>, BusError> {
        let name = name.to_string();
        let service_name = ServiceName::new(&name).map_err(|e| BusError::InvalidName {
            name: name.clone(),
            reason: format!("{e:?}"),
        })?;
        self.node
            .service_builder(&service_name)
            .event()
            .max_listeners(32)
            .max_notifiers(64)
            .max_nodes(64)
            .open_or_create()
            .map_err(|e| ipc("open event service", &name, e))
    }
}
