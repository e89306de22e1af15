//! The reader's and writer's error: one variant per rule of `FORMAT.md`.

use core::fmt;

use crate::TensorName;

/// A header field, named in errors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeaderField {
    /// `header_size`.
    HeaderSize,
    /// `role`.
    Role,
    /// `obs_dim`.
    ObsDim,
    /// `ego_dim`.
    EgoDim,
    /// `veh_dim`.
    VehDim,
    /// `ped_dim`.
    PedDim,
    /// `veh_tokens`.
    VehTokens,
    /// `ped_tokens`.
    PedTokens,
    /// `action_dim`.
    ActionDim,
    /// `hidden_layers`.
    HiddenLayers,
    /// `hidden[i]`.
    Hidden(u8),
    /// `d_model`.
    DModel,
    /// `heads`.
    Heads,
    /// `table_offset`.
    TableOffset,
    /// `data_offset`.
    DataOffset,
    /// The reserved bytes 128..256 (the value is the first non-zero offset).
    Reserved,
}

impl fmt::Display for HeaderField {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            HeaderField::HeaderSize => "header_size",
            HeaderField::Role => "role",
            HeaderField::ObsDim => "obs_dim",
            HeaderField::EgoDim => "ego_dim",
            HeaderField::VehDim => "veh_dim",
            HeaderField::PedDim => "ped_dim",
            HeaderField::VehTokens => "veh_tokens",
            HeaderField::PedTokens => "ped_tokens",
            HeaderField::ActionDim => "action_dim",
            HeaderField::HiddenLayers => "hidden_layers",
            HeaderField::Hidden(i) => return write!(f, "hidden[{i}]"),
            HeaderField::DModel => "d_model",
            HeaderField::Heads => "heads",
            HeaderField::TableOffset => "table_offset",
            HeaderField::DataOffset => "data_offset",
            HeaderField::Reserved => "reserved header bytes",
        };
        f.write_str(name)
    }
}

/// Why a weight file was refused (or could not be written).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WeightsError {
    /// The first 8 bytes are not the format's magic: not a weight file.
    BadMagic,
    /// The file is of a format version this reader does not read.
    UnsupportedVersion {
        /// The version in the file.
        found: u32,
    },
    /// The file is shorter than it must be.
    Truncated {
        /// Bytes the file should have (at least).
        expected: u64,
        /// Bytes it has.
        actual: u64,
    },
    /// The file is longer than its header says.
    TrailingBytes {
        /// Bytes the header says.
        expected: u64,
        /// Bytes the file has.
        actual: u64,
    },
    /// The CRC-32 does not match the contents: the file is corrupted.
    ChecksumMismatch {
        /// The checksum stored in the file.
        stored: u32,
        /// The checksum of its contents.
        computed: u32,
    },
    /// A header field breaks a rule of the format.
    BadHeader {
        /// The field.
        field: HeaderField,
        /// Its value.
        value: u64,
    },
    /// An action limit is not finite, or low is not below high.
    BadActionLimits {
        /// Which action (0 acceleration, 1 steering rate).
        action: u8,
        /// The lower limit.
        low: f32,
        /// The upper limit.
        high: f32,
    },
    /// A dimension is larger than the reader can run.
    CapacityExceeded {
        /// The field.
        field: HeaderField,
        /// Its value in the file.
        value: u32,
        /// The reader's largest.
        max: u32,
    },
    /// The policy was trained on another observation layout.
    LayoutHashMismatch {
        /// The hash in the file.
        file: u64,
        /// The reader's hash.
        reader: u64,
    },
    /// A layout dimension differs from the reader's observation layout.
    LayoutMismatch {
        /// The field.
        field: HeaderField,
        /// The file's value.
        file: u32,
        /// The reader's value.
        reader: u32,
    },
    /// The tensor table has another number of entries than the header calls for.
    TensorCount {
        /// Entries the header calls for.
        expected: u32,
        /// Entries the table has.
        found: u32,
    },
    /// A table entry's name is empty, too long, not ASCII or not NUL-padded.
    BadTensorName {
        /// The entry's index in the table.
        entry: u32,
    },
    /// A tensor the header does not call for.
    UnknownTensor {
        /// Its name.
        name: TensorName,
    },
    /// A tensor appears twice.
    DuplicateTensor {
        /// Its name.
        name: TensorName,
    },
    /// A tensor the header calls for is missing.
    MissingTensor {
        /// Its name.
        name: TensorName,
    },
    /// A tensor's shape disagrees with the header.
    ShapeMismatch {
        /// The tensor.
        name: TensorName,
        /// The shape the header implies (second dimension 0 for a vector).
        expected: [u32; 2],
        /// The shape in the file.
        found: [u32; 2],
    },
    /// A tensor's byte length disagrees with its shape.
    BadTensorLength {
        /// The tensor.
        name: TensorName,
        /// 4 × its element count.
        expected: u64,
        /// The length in the table.
        found: u64,
    },
    /// A tensor's data does not start on a 64-byte boundary.
    MisalignedTensor {
        /// The tensor.
        name: TensorName,
        /// Its offset.
        offset: u64,
    },
    /// A tensor's data lies (partly) outside the data region.
    TensorOutOfBounds {
        /// The tensor.
        name: TensorName,
        /// Its offset.
        offset: u64,
        /// Its length.
        byte_len: u64,
    },
    /// Two tensors' data overlap.
    OverlappingTensors {
        /// The tensor read first.
        first: TensorName,
        /// The tensor that overlaps it.
        second: TensorName,
    },
    /// A byte of padding (outside the table and every tensor) is not zero.
    NonZeroPadding {
        /// Its offset.
        offset: u64,
    },
    /// A parameter is NaN or infinite.
    NonFiniteValue {
        /// The tensor.
        name: TensorName,
        /// The element's index (row-major).
        index: u64,
    },
}

impl fmt::Display for WeightsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use WeightsError::*;
        match *self {
            BadMagic => write!(f, "not a weight file: wrong magic bytes"),
            UnsupportedVersion { found } => write!(
                f,
                "unsupported format version {found} (this reader reads version {})",
                crate::FORMAT_VERSION
            ),
            Truncated { expected, actual } => write!(
                f,
                "truncated file: {actual} bytes, expected {expected}"
            ),
            TrailingBytes { expected, actual } => write!(
                f,
                "trailing bytes: file has {actual} bytes, header says {expected}"
            ),
            ChecksumMismatch { stored, computed } => write!(
                f,
                "checksum mismatch: stored CRC-32 {stored:08x}, contents give {computed:08x} (file corrupted)"
            ),
            BadHeader { field, value } => write!(f, "bad header: {field} = {value}"),
            BadActionLimits { action, low, high } => write!(
                f,
                "bad action limits for action {action}: low {low}, high {high} (need finite low < high)"
            ),
            CapacityExceeded { field, value, max } => write!(
                f,
                "dimension over the runtime's capacity: {field} = {value}, at most {max}"
            ),
            LayoutHashMismatch { file, reader } => write!(
                f,
                "observation layout hash {file:016x} differs from the runtime's {reader:016x} (trained on another layout)"
            ),
            LayoutMismatch {
                field,
                file,
                reader,
            } => write!(
                f,
                "observation layout mismatch: {field} = {file}, the runtime's is {reader}"
            ),
            TensorCount { expected, found } => write!(
                f,
                "tensor table has {found} entries, the header calls for {expected}"
            ),
            BadTensorName { entry } => {
                write!(f, "tensor table entry {entry} has a malformed name")
            }
            UnknownTensor { name } => write!(f, "unknown tensor {name}"),
            DuplicateTensor { name } => write!(f, "tensor {name} appears twice"),
            MissingTensor { name } => write!(f, "missing tensor {name}"),
            ShapeMismatch {
                name,
                expected,
                found,
            } => write!(
                f,
                "tensor {name} has shape {}, the header implies {}",
                crate::Shape { dims: found },
                crate::Shape { dims: expected }
            ),
            BadTensorLength {
                name,
                expected,
                found,
            } => write!(
                f,
                "tensor {name} has byte length {found}, its shape needs {expected}"
            ),
            MisalignedTensor { name, offset } => write!(
                f,
                "tensor {name} starts at offset {offset}, not a multiple of 64"
            ),
            TensorOutOfBounds {
                name,
                offset,
                byte_len,
            } => write!(
                f,
                "tensor {name} ({byte_len} bytes at offset {offset}) points outside the data region"
            ),
            OverlappingTensors { first, second } => {
                write!(f, "tensors {first} and {second} overlap")
            }
            NonZeroPadding { offset } => {
                write!(f, "padding byte at offset {offset} is not zero")
            }
            NonFiniteValue { name, index } => {
                write!(f, "tensor {name} has a NaN or infinite value at index {index}")
            }
        }
    }
}

impl std::error::Error for WeightsError {}
