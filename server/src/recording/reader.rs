//! Reading recorded sessions back: validation with clear errors, tolerant reading of files
//! cut short by a crash, and `usmd recover`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::writer::{FORMAT, SCENARIO_METADATA, SESSION_METADATA};

/// The first bytes of every MCAP file.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

#[derive(Debug, thiserror::Error)]
pub enum SessionFileError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap { path: String },
    #[error("{path}: truncated before its first record: nothing can be read")]
    Empty { path: String },
    #[error("{path}: not a usm-sim recording ({reason}); it can be replayed raw (`usmd replay`) but not re-simulated")]
    Foreign { path: String, reason: String },
    #[error("{path}: recording format {found:?} is not supported by this usmd (it reads {FORMAT})")]
    Format { path: String, found: String },
    #[error("{path}: MCAP: {source}")]
    Mcap { path: String, source: mcap::McapError },
}

/// One recorded message, as it is in the file.
#[derive(Debug, Clone)]
pub struct RecordedMessage {
    pub topic: String,
    /// The protobuf message type (schema name), empty when the channel has no schema.
    pub schema: String,
    pub encoding: String,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

/// The record length limit of a small file (a compressed chunk may hold more than the file).
const MIN_RECORD_LIMIT: usize = 64 << 20;
/// The longest record read from any file.
const MAX_RECORD_BYTES: usize = 1 << 30;

/// A channel of a file: its topic, schema and encoding.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    pub topic: String,
    pub schema_id: u16,
    pub encoding: String,
    pub metadata: BTreeMap<String, String>,
}

/// A schema of a file, with its bytes (`usmd recover` writes them again).
#[derive(Debug, Clone)]
pub struct SchemaInfo {
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

/// One message as the cursor reads it.
#[derive(Debug, Clone)]
pub struct CursorMessage {
    pub channel_id: u16,
    pub sequence: u32,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: Vec<u8>,
}

/// A session file read one record at a time from disk, in memory that does not grow with the
/// file (a chunk at a time). Every length field is untrusted (a damaged or crafted one claims
/// exabytes): the sans-io reader has a record length limit, where the crate's
/// `MessageStream` allocated what a length said and the process aborted (found by the
/// mutated-recordings test). A file cut short ends the messages early (see `truncated`).
pub struct Cursor {
    path: String,
    src: std::io::BufReader<std::fs::File>,
    reader: mcap::sans_io::linear_reader::LinearReader,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub schemas: BTreeMap<u16, SchemaInfo>,
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// Why reading stopped before the end of a complete file.
    pub truncated: Option<String>,
    done: bool,
}

impl std::fmt::Debug for Cursor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cursor").field("path", &self.path).field("done", &self.done).finish_non_exhaustive()
    }
}

impl Cursor {
    /// Open a file at its start; refuses what is not MCAP.
    pub fn open(path: &Path) -> Result<Self, SessionFileError> {
        use std::io::Read as _;
        let p = path.display().to_string();
        let io = |source| SessionFileError::Io { path: p.clone(), source };
        let mut file = std::fs::File::open(path).map_err(io)?;
        let len = usize::try_from(file.metadata().map_err(io)?.len()).unwrap_or(usize::MAX);
        let mut head = Vec::with_capacity(MAGIC.len());
        (&mut file).take(MAGIC.len() as u64).read_to_end(&mut head).map_err(io)?;
        if head.as_slice() != MAGIC {
            if head.len() < MAGIC.len() && MAGIC.starts_with(&head) && !head.is_empty() {
                return Err(SessionFileError::Empty { path: p });
            }
            return Err(SessionFileError::NotMcap { path: p });
        }
        use std::io::Seek as _;
        file.seek(std::io::SeekFrom::Start(0)).map_err(io)?;
        use mcap::sans_io::linear_reader::{LinearReader, LinearReaderOptions};
        let limit = len.clamp(MIN_RECORD_LIMIT, MAX_RECORD_BYTES);
        let reader = LinearReader::new_with_options(
            LinearReaderOptions::default().with_skip_end_magic(true).with_record_length_limit(limit),
        );
        Ok(Self {
            path: p,
            src: std::io::BufReader::with_capacity(256 << 10, file),
            reader,
            metadata: BTreeMap::new(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            truncated: None,
            done: false,
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// The next message of the data section; `None` at its end or at damage.
    pub fn next_message(&mut self) -> Option<CursorMessage> {
        use mcap::sans_io::linear_reader::LinearReadEvent;
        use std::io::Read as _;
        while !self.done {
            let Some(event) = self.reader.next_event() else {
                self.done = true;
                break;
            };
            let record = match event {
                Ok(LinearReadEvent::ReadRequest(n)) => {
                    let buf = self.reader.insert(n);
                    match self.src.read(buf) {
                        Ok(read) => self.reader.notify_read(read),
                        Err(e) => {
                            self.truncated = Some(e.to_string());
                            self.done = true;
                        }
                    }
                    continue;
                }
                Ok(LinearReadEvent::Record { data, opcode }) => mcap::parse_record(opcode, data),
                Err(e) => Err(e),
            };
            match record {
                Ok(mcap::records::Record::Metadata(m)) => {
                    self.metadata.insert(m.name, m.metadata);
                }
                Ok(mcap::records::Record::Schema { header, data }) => {
                    let info = SchemaInfo { name: header.name, encoding: header.encoding, data: data.into_owned() };
                    self.schemas.insert(header.id, info);
                }
                Ok(mcap::records::Record::Channel(c)) => {
                    let info = ChannelInfo {
                        topic: c.topic,
                        schema_id: c.schema_id,
                        encoding: c.message_encoding,
                        metadata: c.metadata,
                    };
                    self.channels.insert(c.id, info);
                }
                Ok(mcap::records::Record::Message { header, data }) => {
                    if !self.channels.contains_key(&header.channel_id) {
                        self.truncated = Some(format!("a message of unknown channel {}", header.channel_id));
                        self.done = true;
                        break;
                    }
                    return Some(CursorMessage {
                        channel_id: header.channel_id,
                        sequence: header.sequence,
                        log_time_ns: header.log_time,
                        publish_time_ns: header.publish_time,
                        data: data.into_owned(),
                    });
                }
                // The summary repeats schemas and channels; the data section ends here.
                Ok(mcap::records::Record::DataEnd(_)) => self.done = true,
                Ok(_) => {}
                Err(e) => {
                    self.truncated = Some(e.to_string());
                    self.done = true;
                }
            }
        }
        None
    }

    /// The channel of a message the cursor returned (always known).
    pub fn channel(&self, id: u16) -> Option<&ChannelInfo> {
        self.channels.get(&id)
    }

    pub fn schema_name(&self, id: u16) -> &str {
        self.schemas.get(&id).map_or("", |s| s.name.as_str())
    }
}

/// The scenario JSON and session facts in a file's metadata, or why it is not a usm-sim
/// recording of this format.
pub fn usm_metadata<'a>(
    path: &str,
    metadata: &'a BTreeMap<String, BTreeMap<String, String>>,
) -> Result<(&'a str, &'a BTreeMap<String, String>), SessionFileError> {
    let foreign = |reason: &str| SessionFileError::Foreign { path: path.to_owned(), reason: reason.to_owned() };
    let session = metadata.get(SESSION_METADATA).ok_or_else(|| foreign("no usm.session metadata record"))?;
    let format = session.get("format").map_or("", String::as_str);
    if format != FORMAT {
        return Err(SessionFileError::Format { path: path.to_owned(), found: format.to_owned() });
    }
    let json = metadata
        .get(SCENARIO_METADATA)
        .and_then(|m| m.get("json"))
        .ok_or_else(|| foreign("no usm.scenario metadata record"))?;
    Ok((json, session))
}

/// A session file read into memory.
#[derive(Debug, Clone)]
pub struct RecordedSession {
    pub path: PathBuf,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub messages: Vec<RecordedMessage>,
    /// Why reading stopped before the end of a complete file (a crash cut it short).
    pub truncated: Option<String>,
}

impl RecordedSession {
    /// Read a file; a file cut short keeps everything before the damage (see `truncated`).
    pub fn read(path: &Path) -> Result<Self, SessionFileError> {
        let mut cursor = Cursor::open(path)?;
        let mut messages = Vec::new();
        while let Some(m) = cursor.next_message() {
            let Some(channel) = cursor.channel(m.channel_id) else { continue };
            messages.push(RecordedMessage {
                topic: channel.topic.clone(),
                schema: cursor.schema_name(channel.schema_id).to_owned(),
                encoding: channel.encoding.clone(),
                log_time_ns: m.log_time_ns,
                publish_time_ns: m.publish_time_ns,
                data: m.data,
            });
        }
        if cursor.metadata.is_empty() && messages.is_empty() && cursor.truncated.is_some() {
            return Err(SessionFileError::Empty { path: cursor.path });
        }
        Ok(Self { path: path.to_owned(), metadata: cursor.metadata, messages, truncated: cursor.truncated })
    }

    /// The scenario JSON and session facts of a usm-sim recording, or why this file is
    /// not one (foreign MCAP files can still be replayed raw).
    pub fn usm_session(&self) -> Result<(&str, &BTreeMap<String, String>), SessionFileError> {
        let path = self.path.display().to_string();
        let found = usm_metadata(&path, &self.metadata)?;
        if !self.messages.iter().any(|m| m.schema.starts_with("usm.v1.")) && !self.messages.is_empty() {
            return Err(SessionFileError::Foreign { path, reason: "no channel with a usm.v1 schema".to_owned() });
        }
        Ok(found)
    }

    /// The recorded simulation id.
    pub fn sim_id(&self) -> Option<&str> {
        self.metadata.get(SESSION_METADATA).and_then(|m| m.get("sim_id")).map(String::as_str)
    }
}

/// What `usmd recover` did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recovered {
    pub messages: usize,
    /// The damage the input ended with, if any.
    pub damage: Option<String>,
}

/// Rewrite a session file (complete, or cut short by a crash) into a complete, indexed one,
/// reading it a record at a time.
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, SessionFileError> {
    let mut cursor = Cursor::open(input)?;
    let out = output.display().to_string();
    let mc = |source| SessionFileError::Mcap { path: out.clone(), source };
    // The first message or the end: the metadata records come before the messages.
    let first = cursor.next_message();
    if cursor.metadata.is_empty() && first.is_none() && cursor.truncated.is_some() {
        return Err(SessionFileError::Empty { path: cursor.path().to_owned() });
    }
    let file = std::fs::File::create(output).map_err(|source| SessionFileError::Io { path: out.clone(), source })?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .library(format!("usmd {} (recover)", env!("CARGO_PKG_VERSION")))
        .profile("")
        .create(std::io::BufWriter::new(file))
        .map_err(mc)?;
    let mut written_metadata = std::collections::BTreeSet::new();
    let mut channel_ids: BTreeMap<u16, u16> = BTreeMap::new();
    let mut count = 0usize;
    let mut next = first;
    while let Some(m) = next {
        for (name, pairs) in &cursor.metadata {
            if written_metadata.insert(name.clone()) {
                w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: pairs.clone() })
                    .map_err(mc)?;
            }
        }
        let id = match channel_ids.get(&m.channel_id) {
            Some(id) => *id,
            None => {
                let Some(channel) = cursor.channel(m.channel_id).cloned() else { break };
                let schema = match cursor.schemas.get(&channel.schema_id) {
                    Some(s) => w.add_schema(&s.name, &s.encoding, &s.data).map_err(mc)?,
                    None => 0,
                };
                let id = w.add_channel(schema, &channel.topic, &channel.encoding, &channel.metadata).map_err(mc)?;
                channel_ids.insert(m.channel_id, id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time_ns,
            publish_time: m.publish_time_ns,
        };
        w.write_to_known_channel(&header, &m.data).map_err(mc)?;
        count += 1;
        next = cursor.next_message();
    }
    for (name, pairs) in &cursor.metadata {
        if written_metadata.insert(name.clone()) {
            w.write_metadata(&mcap::records::Metadata { name: name.clone(), metadata: pairs.clone() }).map_err(mc)?;
        }
    }
    w.finish().map_err(mc)?;
    Ok(Recovered { messages: count, damage: cursor.truncated })
}
