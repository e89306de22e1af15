//! The flat weight file (`.rsuw`) of the RSU's role policies: a writer and a validating reader.
//!
//! The format is specified in `weights/FORMAT.md`: a 256-byte header (architecture, role, action
//! limits, observation-layout hash), a table of named tensors, 64-byte aligned little-endian `f32`
//! data and a CRC-32 over everything. [`WeightFile::parse`] checks every rule of that page before
//! any value is used and returns a [`WeightsError`] naming what is wrong.
//!
//! Main types: [`Header`] (what the network looks like), [`WeightFile`] (a header and its tensors),
//! [`Expectations`] (what the reader can run: layout and capacity), [`WeightsError`].
//!
//! ```
//! use weights::{Expectations, Header, Role, WeightFile};
//!
//! let header = Header {
//!     role: Role::Left,
//!     layout_hash: 0x1234,
//!     obs_dim: 4, ego_dim: 2, veh_dim: 2, ped_dim: 2, veh_tokens: 1, ped_tokens: 1,
//!     action_dim: 2,
//!     hidden: [8, 0, 0, 0],
//!     hidden_layers: 1,
//!     d_model: 0,
//!     heads: 0,
//!     action_low: [-6.0, -0.5],
//!     action_high: [3.0, 0.5],
//! };
//! let file = WeightFile::zeros(header);
//! let bytes = file.to_bytes().unwrap();
//! let back = WeightFile::parse(&bytes, &Expectations::matching(&header)).unwrap();
//! assert_eq!(back, file);
//! ```
#![warn(missing_docs)]

mod crc32;
mod error;

use core::fmt;

pub use crc32::crc32;
pub use error::{HeaderField, WeightsError};

/// The file's first 8 bytes.
pub const MAGIC: [u8; 8] = *b"RSUW\r\n\x1a\n";
/// The format version this crate writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Size of the fixed header in bytes.
pub const HEADER_SIZE: usize = 256;
/// Size of one tensor-table entry in bytes.
pub const TABLE_ENTRY_SIZE: usize = 64;
/// Alignment of the data region and of every tensor, in bytes.
pub const ALIGN: usize = 64;
/// Size of the trailing checksum in bytes.
pub const CHECKSUM_SIZE: usize = 4;
/// Most hidden layers a trunk may have.
pub const MAX_HIDDEN_LAYERS: usize = 4;
/// Longest tensor name, in bytes.
pub const MAX_NAME_LEN: usize = 31;
/// The number of actions: acceleration and steering rate (paper eq. 2).
pub const ACTION_DIM: u32 = 2;

/// Which movement through the junction a policy drives (the paper's role-specific actors).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// Left turn.
    Left = 0,
    /// Straight across.
    Straight = 1,
    /// Right turn.
    Right = 2,
}

impl Role {
    /// All roles, in file-code order.
    pub const ALL: [Role; 3] = [Role::Left, Role::Straight, Role::Right];

    /// The role for a file or wire code, if it is one.
    pub fn from_code(code: u32) -> Option<Role> {
        match code {
            0 => Some(Role::Left),
            1 => Some(Role::Straight),
            2 => Some(Role::Right),
            _ => None,
        }
    }

    /// The lower-case name, as used in file names (`left.rsuw`).
    pub fn name(self) -> &'static str {
        match self {
            Role::Left => "left",
            Role::Straight => "straight",
            Role::Right => "right",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The architecture header of a weight file: everything needed to size and run the network.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Header {
    /// The movement this policy drives.
    pub role: Role,
    /// Hash of the observation layout it was trained on.
    pub layout_hash: u64,
    /// Length of the flat observation.
    pub obs_dim: u32,
    /// Features of the ego token.
    pub ego_dim: u32,
    /// Features of one vehicle token.
    pub veh_dim: u32,
    /// Features of one pedestrian token.
    pub ped_dim: u32,
    /// Number of vehicle tokens.
    pub veh_tokens: u32,
    /// Number of pedestrian tokens.
    pub ped_tokens: u32,
    /// Number of actions (always [`ACTION_DIM`]).
    pub action_dim: u32,
    /// Hidden widths of the trunk; entries past `hidden_layers` are zero.
    pub hidden: [u32; MAX_HIDDEN_LAYERS],
    /// Number of hidden layers in use.
    pub hidden_layers: u32,
    /// Width of the attention branch, 0 if the file has none.
    pub d_model: u32,
    /// Attention heads, 0 if the file has no attention branch.
    pub heads: u32,
    /// Lower limit of each action (m/s², rad/s).
    pub action_low: [f32; 2],
    /// Upper limit of each action (m/s², rad/s).
    pub action_high: [f32; 2],
}

impl Header {
    /// The hidden widths in use.
    pub fn hidden(&self) -> &[u32] {
        let n = (self.hidden_layers as usize).min(MAX_HIDDEN_LAYERS);
        &self.hidden[..n]
    }

    /// Width of the last hidden layer (the trunk's output), 0 if the header has no layers.
    pub fn trunk_out(&self) -> u32 {
        self.hidden().last().copied().unwrap_or(0)
    }

    /// Whether the network has the attention branch.
    pub fn has_attention(&self) -> bool {
        self.d_model > 0
    }

    /// The tensors a file with this header holds, in the writer's order.
    pub fn expected_tensors(&self) -> impl Iterator<Item = TensorSpec> + '_ {
        let layers = self.hidden();
        let trunk = layers.iter().enumerate().flat_map(move |(i, &w)| {
            let input = if i == 0 { self.obs_dim } else { layers[i - 1] };
            [
                TensorSpec::new(TensorName::indexed("trunk.", i, ".weight"), [w, input]),
                TensorSpec::new(TensorName::indexed("trunk.", i, ".bias"), [w, 0]),
            ]
        });
        let out = self.trunk_out();
        let head = [
            TensorSpec::new(
                TensorName::from_static("head.weight"),
                [self.action_dim, out],
            ),
            TensorSpec::new(TensorName::from_static("head.bias"), [self.action_dim, 0]),
        ];
        let d = self.d_model;
        let attention = [
            ("embed.ego.weight", [d, self.ego_dim]),
            ("embed.ego.bias", [d, 0]),
            ("embed.veh.weight", [d, self.veh_dim]),
            ("embed.veh.bias", [d, 0]),
            ("embed.ped.weight", [d, self.ped_dim]),
            ("embed.ped.bias", [d, 0]),
            ("attn.q.weight", [d, d]),
            ("attn.q.bias", [d, 0]),
            ("attn.k.weight", [d, d]),
            ("attn.k.bias", [d, 0]),
            ("attn.v.weight", [d, d]),
            ("attn.v.bias", [d, 0]),
            ("attn.out.weight", [out, d]),
            ("attn.out.bias", [out, 0]),
        ];
        let attention = attention
            .into_iter()
            .filter(move |_| d > 0)
            .map(|(n, s)| TensorSpec::new(TensorName::from_static(n), s));
        trunk.chain(head).chain(attention)
    }

    /// Number of tensors a file with this header holds.
    pub fn tensor_count(&self) -> usize {
        self.expected_tensors().count()
    }

    /// Number of parameters of the network.
    pub fn parameter_count(&self) -> usize {
        self.expected_tensors().map(|t| t.len()).sum()
    }
}

/// A tensor name: at most [`MAX_NAME_LEN`] ASCII bytes, stored NUL-padded as in the file.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct TensorName {
    bytes: [u8; 32],
}

impl TensorName {
    /// A name from text. Returns `None` if it is empty, too long, or not printable ASCII.
    pub fn new(name: &str) -> Option<TensorName> {
        let b = name.as_bytes();
        if b.is_empty() || b.len() > MAX_NAME_LEN || !b.iter().all(|c| c.is_ascii_graphic()) {
            return None;
        }
        let mut bytes = [0u8; 32];
        bytes[..b.len()].copy_from_slice(b);
        Some(TensorName { bytes })
    }

    fn from_static(name: &'static str) -> TensorName {
        match TensorName::new(name) {
            Some(n) => n,
            None => unreachable!("built-in tensor names are valid"),
        }
    }

    fn indexed(prefix: &str, i: usize, suffix: &str) -> TensorName {
        let mut bytes = [0u8; 32];
        let digit = [b'0' + (i % 10) as u8];
        let mut at = 0;
        for part in [prefix.as_bytes(), &digit, suffix.as_bytes()] {
            bytes[at..at + part.len()].copy_from_slice(part);
            at += part.len();
        }
        TensorName { bytes }
    }

    /// The raw 32 bytes, as stored in the file.
    pub fn raw(&self) -> [u8; 32] {
        self.bytes
    }

    /// The name's text (the bytes before the first NUL; non-ASCII bytes are shown escaped by
    /// `Display`).
    pub fn as_str(&self) -> &str {
        let end = self.bytes.iter().position(|&c| c == 0).unwrap_or(32);
        core::str::from_utf8(&self.bytes[..end]).unwrap_or("<invalid>")
    }
}

impl fmt::Display for TensorName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let end = self.bytes.iter().position(|&c| c == 0).unwrap_or(32);
        for &c in &self.bytes[..end] {
            if c.is_ascii_graphic() {
                write!(f, "{}", c as char)?;
            } else {
                write!(f, "\\x{c:02x}")?;
            }
        }
        Ok(())
    }
}

impl fmt::Debug for TensorName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "\"{self}\"")
    }
}

/// A tensor's shape: one or two dimensions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    /// The dimensions; the second is 0 for a vector.
    pub dims: [u32; 2],
}

impl Shape {
    /// The rank: 1 for a vector, 2 for a matrix.
    pub fn rank(&self) -> u32 {
        if self.dims[1] == 0 {
            1
        } else {
            2
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.dims[0] as usize * (self.dims[1].max(1) as usize)
    }

    /// Whether the shape has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.dims[1] == 0 {
            write!(f, "[{}]", self.dims[0])
        } else {
            write!(f, "[{}, {}]", self.dims[0], self.dims[1])
        }
    }
}

/// A tensor a header calls for: its name and shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// The name.
    pub name: TensorName,
    /// The shape.
    pub shape: Shape,
}

impl TensorSpec {
    fn new(name: TensorName, dims: [u32; 2]) -> TensorSpec {
        TensorSpec {
            name,
            shape: Shape { dims },
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.len()
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.shape.is_empty()
    }
}

/// One named tensor and its values (row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// The name.
    pub name: TensorName,
    /// The shape.
    pub shape: Shape,
    /// The values, `shape.len()` of them, row-major.
    pub data: Vec<f32>,
}

/// What a reader can run: the observation layout it builds and the capacity it has.
///
/// The runtime builds this from its own constants; a file that disagrees is refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expectations {
    /// The reader's observation-layout hash.
    pub layout_hash: u64,
    /// The reader's flat-observation length.
    pub obs_dim: u32,
    /// The reader's ego-token width.
    pub ego_dim: u32,
    /// The reader's vehicle-token width.
    pub veh_dim: u32,
    /// The reader's pedestrian-token width.
    pub ped_dim: u32,
    /// The reader's number of vehicle tokens.
    pub veh_tokens: u32,
    /// The reader's number of pedestrian tokens.
    pub ped_tokens: u32,
    /// Widest hidden layer the reader can run.
    pub max_hidden_width: u32,
    /// Widest attention branch the reader can run.
    pub max_d_model: u32,
    /// Most attention heads the reader can run.
    pub max_heads: u32,
}

impl Expectations {
    /// Expectations that accept exactly the layout of `header`, with a generous capacity
    /// (4096 wide, 16 heads). For tools and tests.
    pub fn matching(header: &Header) -> Expectations {
        Expectations {
            layout_hash: header.layout_hash,
            obs_dim: header.obs_dim,
            ego_dim: header.ego_dim,
            veh_dim: header.veh_dim,
            ped_dim: header.ped_dim,
            veh_tokens: header.veh_tokens,
            ped_tokens: header.ped_tokens,
            max_hidden_width: 4096,
            max_d_model: 4096,
            max_heads: 16,
        }
    }
}

/// A weight file in memory: a header and exactly the tensors it calls for.
#[derive(Clone, Debug, PartialEq)]
pub struct WeightFile {
    /// The architecture header.
    pub header: Header,
    /// The tensors, in the writer's order ([`Header::expected_tensors`]).
    pub tensors: Vec<Tensor>,
}

impl WeightFile {
    /// A file with every tensor the header calls for, filled with zeros.
    pub fn zeros(header: Header) -> WeightFile {
        let tensors = header
            .expected_tensors()
            .map(|s| Tensor {
                name: s.name,
                shape: s.shape,
                data: vec![0.0; s.len()],
            })
            .collect();
        WeightFile { header, tensors }
    }

    /// The tensor with this name.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.tensors.iter().find(|t| t.name.as_str() == name)
    }

    /// The tensor with this name, mutable.
    pub fn tensor_mut(&mut self, name: &str) -> Option<&mut Tensor> {
        self.tensors.iter_mut().find(|t| t.name.as_str() == name)
    }

    /// Serialises the file. Fails with the reader's error if the header or tensors break a rule
    /// of the format (so a written file always reads back).
    pub fn to_bytes(&self) -> Result<Vec<u8>, WeightsError> {
        check_header(&self.header)?;
        let specs: Vec<TensorSpec> = self.header.expected_tensors().collect();
        for (i, spec) in specs.iter().enumerate() {
            let t = self
                .tensors
                .get(i)
                .ok_or(WeightsError::MissingTensor { name: spec.name })?;
            if spec.name != t.name {
                return Err(WeightsError::UnknownTensor { name: t.name });
            }
            if spec.shape != t.shape || t.data.len() != spec.len() {
                return Err(WeightsError::ShapeMismatch {
                    name: t.name,
                    expected: spec.shape.dims,
                    found: t.shape.dims,
                });
            }
            if let Some(index) = t.data.iter().position(|v| !v.is_finite()) {
                return Err(WeightsError::NonFiniteValue {
                    name: t.name,
                    index: index as u64,
                });
            }
        }
        if let Some(extra) = self.tensors.get(specs.len()) {
            return Err(WeightsError::UnknownTensor { name: extra.name });
        }
        let table_end = HEADER_SIZE + TABLE_ENTRY_SIZE * specs.len();
        let data_offset = align_up(table_end);
        let mut offsets = Vec::with_capacity(specs.len());
        let mut at = data_offset;
        for s in &specs {
            offsets.push(at);
            at = align_up(at + 4 * s.len());
        }
        let file_size = at + CHECKSUM_SIZE;
        let mut out = vec![0u8; file_size];
        write_header(
            &mut out,
            &self.header,
            specs.len() as u32,
            data_offset,
            file_size,
        );
        for (i, (t, &off)) in self.tensors.iter().zip(&offsets).enumerate() {
            let e = HEADER_SIZE + i * TABLE_ENTRY_SIZE;
            out[e..e + 32].copy_from_slice(&t.name.raw());
            put_u32(&mut out, e + 32, t.shape.rank());
            put_u32(&mut out, e + 36, t.shape.dims[0]);
            put_u32(&mut out, e + 40, t.shape.dims[1]);
            put_u64(&mut out, e + 48, off as u64);
            put_u64(&mut out, e + 56, 4 * t.data.len() as u64);
            for (j, v) in t.data.iter().enumerate() {
                out[off + 4 * j..off + 4 * j + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
        seal(&mut out);
        Ok(out)
    }

    /// Reads and validates a file against what the reader can run. Checks every rule of
    /// `FORMAT.md`, in the order given there, before returning anything.
    pub fn parse(bytes: &[u8], expect: &Expectations) -> Result<WeightFile, WeightsError> {
        let raw = RawHeader::read(bytes)?;
        let header = raw.header;
        check_header(&header)?;
        check_expectations(&header, expect)?;
        let table = read_table(bytes, &raw)?;
        let mut tensors = Vec::with_capacity(table.len());
        for spec in header.expected_tensors() {
            let entry = table
                .iter()
                .find(|e| e.name == spec.name)
                .ok_or(WeightsError::MissingTensor { name: spec.name })?;
            let body = &bytes[entry.offset..entry.offset + entry.byte_len];
            let mut data = Vec::with_capacity(spec.len());
            for (index, chunk) in body.chunks_exact(4).enumerate() {
                let v = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
                if !v.is_finite() {
                    return Err(WeightsError::NonFiniteValue {
                        name: spec.name,
                        index: index as u64,
                    });
                }
                data.push(v);
            }
            tensors.push(Tensor {
                name: spec.name,
                shape: spec.shape,
                data,
            });
        }
        Ok(WeightFile { header, tensors })
    }

    /// Reads only the fixed header, after the magic, version, size and checksum checks. For tools
    /// that show a file they cannot run.
    pub fn parse_header(bytes: &[u8]) -> Result<Header, WeightsError> {
        let raw = RawHeader::read(bytes)?;
        check_header(&raw.header)?;
        Ok(raw.header)
    }

    /// The tensor table as the file stores it (name, shape, offset, byte length), after the same
    /// checks as [`WeightFile::parse`]. For `rsu inspect`.
    pub fn table(bytes: &[u8], expect: &Expectations) -> Result<Vec<TableEntry>, WeightsError> {
        WeightFile::parse(bytes, expect)?;
        read_table(bytes, &RawHeader::read(bytes)?)
    }
}

/// One tensor-table entry as stored in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TableEntry {
    /// The name.
    pub name: TensorName,
    /// The shape.
    pub shape: Shape,
    /// Offset of the data from the start of the file.
    pub offset: usize,
    /// Length of the data in bytes.
    pub byte_len: usize,
}

/// Recomputes and stores the checksum of a serialised file in place (its last 4 bytes). For tests
/// and tools that build files by hand; the writer calls it itself.
pub fn seal(bytes: &mut [u8]) {
    if bytes.len() < CHECKSUM_SIZE {
        return;
    }
    let n = bytes.len() - CHECKSUM_SIZE;
    let c = crc32(&bytes[..n]);
    bytes[n..].copy_from_slice(&c.to_le_bytes());
}

fn align_up(x: usize) -> usize {
    x.div_ceil(ALIGN) * ALIGN
}

fn put_u32(out: &mut [u8], at: usize, v: u32) {
    out[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn put_u64(out: &mut [u8], at: usize, v: u64) {
    out[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

fn get_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn get_u64(b: &[u8], at: usize) -> u64 {
    let mut x = [0u8; 8];
    x.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(x)
}

fn get_f32(b: &[u8], at: usize) -> f32 {
    f32::from_bits(get_u32(b, at))
}

fn write_header(out: &mut [u8], h: &Header, count: u32, data_offset: usize, file_size: usize) {
    out[0..8].copy_from_slice(&MAGIC);
    put_u32(out, 8, FORMAT_VERSION);
    put_u32(out, 12, HEADER_SIZE as u32);
    put_u64(out, 16, file_size as u64);
    put_u64(out, 24, h.layout_hash);
    put_u32(out, 32, h.role as u32);
    for (i, v) in [
        h.obs_dim,
        h.ego_dim,
        h.veh_dim,
        h.ped_dim,
        h.veh_tokens,
        h.ped_tokens,
        h.action_dim,
        h.hidden_layers,
    ]
    .into_iter()
    .enumerate()
    {
        put_u32(out, 36 + 4 * i, v);
    }
    for (i, &w) in h.hidden.iter().enumerate() {
        put_u32(out, 68 + 4 * i, w);
    }
    put_u32(out, 84, h.d_model);
    put_u32(out, 88, h.heads);
    for (i, v) in [
        h.action_low[0],
        h.action_low[1],
        h.action_high[0],
        h.action_high[1],
    ]
    .into_iter()
    .enumerate()
    {
        out[92 + 4 * i..96 + 4 * i].copy_from_slice(&v.to_le_bytes());
    }
    put_u32(out, 108, count);
    put_u64(out, 112, HEADER_SIZE as u64);
    put_u64(out, 120, data_offset as u64);
}

/// The header fields that frame the file, read after the size and checksum checks.
struct RawHeader {
    header: Header,
    tensor_count: usize,
    data_offset: usize,
    file_size: usize,
}

impl RawHeader {
    fn read(b: &[u8]) -> Result<RawHeader, WeightsError> {
        if b.len() < 16 {
            return Err(WeightsError::Truncated {
                expected: 16,
                actual: b.len() as u64,
            });
        }
        if b[0..8] != MAGIC {
            return Err(WeightsError::BadMagic);
        }
        let version = get_u32(b, 8);
        if version != FORMAT_VERSION {
            return Err(WeightsError::UnsupportedVersion { found: version });
        }
        if b.len() < HEADER_SIZE {
            return Err(WeightsError::Truncated {
                expected: HEADER_SIZE as u64,
                actual: b.len() as u64,
            });
        }
        let header_size = get_u32(b, 12);
        if header_size as usize != HEADER_SIZE {
            return Err(WeightsError::BadHeader {
                field: HeaderField::HeaderSize,
                value: u64::from(header_size),
            });
        }
        let file_size = get_u64(b, 16);
        if (b.len() as u64) < file_size {
            return Err(WeightsError::Truncated {
                expected: file_size,
                actual: b.len() as u64,
            });
        }
        if (b.len() as u64) > file_size {
            return Err(WeightsError::TrailingBytes {
                expected: file_size,
                actual: b.len() as u64,
            });
        }
        let n = b.len() - CHECKSUM_SIZE;
        let stored = get_u32(b, n);
        let computed = crc32(&b[..n]);
        if stored != computed {
            return Err(WeightsError::ChecksumMismatch { stored, computed });
        }
        if let Some(at) = (128..HEADER_SIZE).find(|&i| b[i] != 0) {
            return Err(WeightsError::BadHeader {
                field: HeaderField::Reserved,
                value: at as u64,
            });
        }
        let role_code = get_u32(b, 32);
        let role = Role::from_code(role_code).ok_or(WeightsError::BadHeader {
            field: HeaderField::Role,
            value: u64::from(role_code),
        })?;
        let u = |i: usize| get_u32(b, 36 + 4 * i);
        let header = Header {
            role,
            layout_hash: get_u64(b, 24),
            obs_dim: u(0),
            ego_dim: u(1),
            veh_dim: u(2),
            ped_dim: u(3),
            veh_tokens: u(4),
            ped_tokens: u(5),
            action_dim: u(6),
            hidden_layers: u(7),
            hidden: [
                get_u32(b, 68),
                get_u32(b, 72),
                get_u32(b, 76),
                get_u32(b, 80),
            ],
            d_model: get_u32(b, 84),
            heads: get_u32(b, 88),
            action_low: [get_f32(b, 92), get_f32(b, 96)],
            action_high: [get_f32(b, 100), get_f32(b, 104)],
        };
        let table_offset = get_u64(b, 112);
        if table_offset != HEADER_SIZE as u64 {
            return Err(WeightsError::BadHeader {
                field: HeaderField::TableOffset,
                value: table_offset,
            });
        }
        Ok(RawHeader {
            header,
            tensor_count: get_u32(b, 108) as usize,
            data_offset: usize::try_from(get_u64(b, 120)).unwrap_or(usize::MAX),
            file_size: b.len(),
        })
    }
}

fn check_header(h: &Header) -> Result<(), WeightsError> {
    let bad = |field, value: u32| WeightsError::BadHeader {
        field,
        value: u64::from(value),
    };
    if h.action_dim != ACTION_DIM {
        return Err(bad(HeaderField::ActionDim, h.action_dim));
    }
    if h.hidden_layers == 0 || h.hidden_layers as usize > MAX_HIDDEN_LAYERS {
        return Err(bad(HeaderField::HiddenLayers, h.hidden_layers));
    }
    for (i, &w) in h.hidden.iter().enumerate() {
        let used = i < h.hidden_layers as usize;
        if used == (w == 0) {
            return Err(bad(HeaderField::Hidden(i as u8), w));
        }
    }
    for (field, v) in [
        (HeaderField::ObsDim, h.obs_dim),
        (HeaderField::EgoDim, h.ego_dim),
        (HeaderField::VehDim, h.veh_dim),
        (HeaderField::PedDim, h.ped_dim),
    ] {
        if v == 0 {
            return Err(bad(field, v));
        }
    }
    if (h.d_model == 0) != (h.heads == 0) || (h.heads > 0 && !h.d_model.is_multiple_of(h.heads)) {
        return Err(bad(HeaderField::Heads, h.heads));
    }
    for a in 0..2 {
        let (lo, hi) = (h.action_low[a], h.action_high[a]);
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(WeightsError::BadActionLimits {
                action: a as u8,
                low: lo,
                high: hi,
            });
        }
    }
    Ok(())
}

fn check_expectations(h: &Header, e: &Expectations) -> Result<(), WeightsError> {
    for (i, &w) in h.hidden().iter().enumerate() {
        if w > e.max_hidden_width {
            return Err(WeightsError::CapacityExceeded {
                field: HeaderField::Hidden(i as u8),
                value: w,
                max: e.max_hidden_width,
            });
        }
    }
    if h.d_model > e.max_d_model {
        return Err(WeightsError::CapacityExceeded {
            field: HeaderField::DModel,
            value: h.d_model,
            max: e.max_d_model,
        });
    }
    if h.heads > e.max_heads {
        return Err(WeightsError::CapacityExceeded {
            field: HeaderField::Heads,
            value: h.heads,
            max: e.max_heads,
        });
    }
    if h.layout_hash != e.layout_hash {
        return Err(WeightsError::LayoutHashMismatch {
            file: h.layout_hash,
            reader: e.layout_hash,
        });
    }
    for (field, file, reader) in [
        (HeaderField::ObsDim, h.obs_dim, e.obs_dim),
        (HeaderField::EgoDim, h.ego_dim, e.ego_dim),
        (HeaderField::VehDim, h.veh_dim, e.veh_dim),
        (HeaderField::PedDim, h.ped_dim, e.ped_dim),
        (HeaderField::VehTokens, h.veh_tokens, e.veh_tokens),
        (HeaderField::PedTokens, h.ped_tokens, e.ped_tokens),
    ] {
        if file != reader {
            return Err(WeightsError::LayoutMismatch {
                field,
                file,
                reader,
            });
        }
    }
    Ok(())
}

fn read_table(b: &[u8], raw: &RawHeader) -> Result<Vec<TableEntry>, WeightsError> {
    let h = &raw.header;
    let expected_count = h.tensor_count();
    if raw.tensor_count != expected_count {
        return Err(WeightsError::TensorCount {
            expected: expected_count as u32,
            found: raw.tensor_count.min(u32::MAX as usize) as u32,
        });
    }
    let table_end = HEADER_SIZE + TABLE_ENTRY_SIZE * raw.tensor_count;
    let data_end = raw.file_size - CHECKSUM_SIZE;
    if !raw.data_offset.is_multiple_of(ALIGN)
        || raw.data_offset < table_end
        || raw.data_offset > data_end
    {
        return Err(WeightsError::BadHeader {
            field: HeaderField::DataOffset,
            value: raw.data_offset as u64,
        });
    }
    let mut entries: Vec<TableEntry> = Vec::with_capacity(raw.tensor_count);
    for i in 0..raw.tensor_count {
        let e = HEADER_SIZE + i * TABLE_ENTRY_SIZE;
        let mut name_bytes = [0u8; 32];
        name_bytes.copy_from_slice(&b[e..e + 32]);
        let name = TensorName { bytes: name_bytes };
        let len = name_bytes.iter().position(|&c| c == 0).unwrap_or(32);
        let valid = len > 0
            && len <= MAX_NAME_LEN
            && name_bytes[..len].iter().all(|c| c.is_ascii_graphic())
            && name_bytes[len..].iter().all(|&c| c == 0);
        if !valid {
            return Err(WeightsError::BadTensorName { entry: i as u32 });
        }
        let spec = h
            .expected_tensors()
            .find(|s| s.name == name)
            .ok_or(WeightsError::UnknownTensor { name })?;
        if entries.iter().any(|x| x.name == name) {
            return Err(WeightsError::DuplicateTensor { name });
        }
        let rank = get_u32(b, e + 32);
        let dims = [get_u32(b, e + 36), get_u32(b, e + 40)];
        if rank != spec.shape.rank() || dims != spec.shape.dims || get_u32(b, e + 44) != 0 {
            return Err(WeightsError::ShapeMismatch {
                name,
                expected: spec.shape.dims,
                found: dims,
            });
        }
        let offset = get_u64(b, e + 48);
        let byte_len = get_u64(b, e + 56);
        if byte_len != 4 * spec.len() as u64 {
            return Err(WeightsError::BadTensorLength {
                name,
                expected: 4 * spec.len() as u64,
                found: byte_len,
            });
        }
        if !offset.is_multiple_of(ALIGN as u64) {
            return Err(WeightsError::MisalignedTensor { name, offset });
        }
        let in_bounds = offset >= raw.data_offset as u64
            && offset
                .checked_add(byte_len)
                .is_some_and(|end| end <= data_end as u64);
        if !in_bounds {
            return Err(WeightsError::TensorOutOfBounds {
                name,
                offset,
                byte_len,
            });
        }
        let (offset, byte_len) = (offset as usize, byte_len as usize);
        if let Some(other) = entries
            .iter()
            .find(|x| offset < x.offset + x.byte_len && x.offset < offset + byte_len)
        {
            return Err(WeightsError::OverlappingTensors {
                first: other.name,
                second: name,
            });
        }
        entries.push(TableEntry {
            name,
            shape: spec.shape,
            offset,
            byte_len,
        });
    }
    // Every byte of the data region outside the tensors is zero padding.
    let mut spans: Vec<(usize, usize)> = entries
        .iter()
        .map(|e| (e.offset, e.offset + e.byte_len))
        .collect();
    spans.sort_unstable();
    let mut at = raw.data_offset;
    for (start, end) in spans.into_iter().chain([(data_end, data_end)]) {
        if let Some(i) = b[at..start].iter().position(|&c| c != 0) {
            return Err(WeightsError::NonZeroPadding {
                offset: (at + i) as u64,
            });
        }
        at = end;
    }
    // Likewise the bytes between the table's end and the data region.
    if let Some(i) = b[table_end..raw.data_offset].iter().position(|&c| c != 0) {
        return Err(WeightsError::NonZeroPadding {
            offset: (table_end + i) as u64,
        });
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn small_header() -> Header {
        Header {
            role: Role::Straight,
            layout_hash: 0xfeed_beef,
            obs_dim: 5,
            ego_dim: 3,
            veh_dim: 2,
            ped_dim: 2,
            veh_tokens: 2,
            ped_tokens: 1,
            action_dim: 2,
            hidden: [4, 3, 0, 0],
            hidden_layers: 2,
            d_model: 4,
            heads: 2,
            action_low: [-6.0, -0.4],
            action_high: [3.0, 0.4],
        }
    }

    #[test]
    fn tensor_list_matches_format_page() {
        let names: Vec<String> = small_header()
            .expected_tensors()
            .map(|t| t.name.to_string())
            .collect();
        assert_eq!(names[0], "trunk.0.weight");
        assert_eq!(names[3], "trunk.1.bias");
        assert_eq!(names[4], "head.weight");
        assert_eq!(names.last().map(String::as_str), Some("attn.out.bias"));
        assert_eq!(names.len(), 4 + 2 + 14);
        let mut no_attn = small_header();
        no_attn.d_model = 0;
        no_attn.heads = 0;
        assert_eq!(no_attn.tensor_count(), 6);
    }

    #[test]
    fn layout_is_aligned_and_sized() {
        let bytes = WeightFile::zeros(small_header()).to_bytes().unwrap();
        assert_eq!(get_u64(&bytes, 16) as usize, bytes.len());
        assert_eq!((bytes.len() - CHECKSUM_SIZE) % ALIGN, 0);
        let table = WeightFile::table(&bytes, &Expectations::matching(&small_header())).unwrap();
        assert!(table.iter().all(|e| e.offset % ALIGN == 0));
    }

    #[test]
    fn tensor_name_rules() {
        assert!(TensorName::new("").is_none());
        assert!(TensorName::new("a b").is_none());
        assert!(TensorName::new(&"x".repeat(32)).is_none());
        assert_eq!(TensorName::new("head.bias").unwrap().as_str(), "head.bias");
        assert_eq!(
            TensorName::indexed("trunk.", 3, ".bias").as_str(),
            "trunk.3.bias"
        );
    }
}
