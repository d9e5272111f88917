//! The messages of `proto/rollout.proto`, hand-written for `prost` (no `protoc` needed), the
//! same file as a `FileDescriptorSet` built with `prost-types` (the schema data of a
//! protobuf `/rollout/step` channel), the JSON Schema of a `json` channel, and the check
//! that a channel's protobuf schema really is this one.
//!
//! Keep the structs, [`file_descriptor_set`] and `proto/rollout.proto` in step: the test
//! `mcap::descriptor_matches_proto_file` compares the descriptor with the `.proto` text.

use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{
    DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet,
    OneofDescriptorProto,
};

/// Protobuf package of the rollout messages.
pub const PACKAGE: &str = "riskcert.rollout.v1";
/// File name of the rollout messages inside the descriptor set.
pub const FILE_NAME: &str = "riskcert/rollout/v1/rollout.proto";
/// Fully qualified name of [`Step`]: the schema name a protobuf `/rollout/step` channel must carry.
pub const STEP_NAME: &str = "riskcert.rollout.v1.Step";
/// Fully qualified name of [`Episode`]: the schema name of a protobuf `/rollout/episode` channel.
pub const EPISODE_NAME: &str = "riskcert.rollout.v1.Episode";
/// Fully qualified name of [`RunMetadata`].
pub const RUN_METADATA_NAME: &str = "riskcert.rollout.v1.RunMetadata";

/// One environment step (`riskcert.rollout.v1.Step`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Step {
    /// Episode id; episodes are ordered by first appearance.
    #[prost(uint64, tag = "1")]
    pub episode: u64,
    /// Step index inside the episode, 0, 1, 2, …
    #[prost(uint64, tag = "2")]
    pub t: u64,
    /// Observation s_t.
    #[prost(float, repeated, tag = "3")]
    pub observation: Vec<f32>,
    /// Action a_t.
    #[prost(float, repeated, tag = "4")]
    pub action: Vec<f32>,
    /// Reward r_t.
    #[prost(double, tag = "5")]
    pub reward: f64,
    /// The episode ended in a terminal state after this step.
    #[prost(bool, tag = "6")]
    pub terminated: bool,
    /// The episode was cut by a time limit after this step.
    #[prost(bool, tag = "7")]
    pub truncated: bool,
}

/// Optional per-episode summary (`riskcert.rollout.v1.Episode`), cross-checked against the steps.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Episode {
    /// Episode id, as in [`Step::episode`].
    #[prost(uint64, tag = "1")]
    pub episode: u64,
    /// Number of steps.
    #[prost(uint64, tag = "2")]
    pub steps: u64,
    /// The last step's `terminated`.
    #[prost(bool, tag = "3")]
    pub terminated: bool,
    /// The last step's `truncated`.
    #[prost(bool, tag = "4")]
    pub truncated: bool,
    /// Environment seed of the episode's reset, if known.
    #[prost(int64, optional, tag = "5")]
    pub seed: Option<i64>,
}

/// The well-known keys of the `rollout` Metadata record, typed (`riskcert.rollout.v1.RunMetadata`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct RunMetadata {
    /// Gymnasium environment id.
    #[prost(string, tag = "1")]
    pub env_id: String,
    /// Identifier of the policy.
    #[prost(string, tag = "2")]
    pub policy_id: String,
    /// Discount factor.
    #[prost(double, tag = "3")]
    pub discount: f64,
    /// Known range `[min, max]` of episode returns.
    #[prost(double, repeated, tag = "4")]
    pub return_range: Vec<f64>,
    /// Time limit in steps.
    #[prost(uint64, tag = "5")]
    pub max_episode_steps: u64,
}

/// One field of a message as the descriptor declares it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldSpec {
    /// Field name.
    pub name: &'static str,
    /// Field number.
    pub number: i32,
    /// Scalar type.
    pub ty: Type,
    /// `repeated` (true) or singular.
    pub repeated: bool,
    /// Declared `optional` in proto3 (explicit presence).
    pub optional: bool,
}

const fn f(name: &'static str, number: i32, ty: Type, repeated: bool) -> FieldSpec {
    FieldSpec {
        name,
        number,
        ty,
        repeated,
        optional: false,
    }
}

/// Fields of `Step`, in declaration order.
pub const STEP_FIELDS: &[FieldSpec] = &[
    f("episode", 1, Type::Uint64, false),
    f("t", 2, Type::Uint64, false),
    f("observation", 3, Type::Float, true),
    f("action", 4, Type::Float, true),
    f("reward", 5, Type::Double, false),
    f("terminated", 6, Type::Bool, false),
    f("truncated", 7, Type::Bool, false),
];

/// Fields of `Episode`, in declaration order.
pub const EPISODE_FIELDS: &[FieldSpec] = &[
    f("episode", 1, Type::Uint64, false),
    f("steps", 2, Type::Uint64, false),
    f("terminated", 3, Type::Bool, false),
    f("truncated", 4, Type::Bool, false),
    FieldSpec {
        optional: true,
        ..f("seed", 5, Type::Int64, false)
    },
];

/// Fields of `RunMetadata`, in declaration order.
pub const RUN_METADATA_FIELDS: &[FieldSpec] = &[
    f("env_id", 1, Type::String, false),
    f("policy_id", 2, Type::String, false),
    f("discount", 3, Type::Double, false),
    f("return_range", 4, Type::Double, true),
    f("max_episode_steps", 5, Type::Uint64, false),
];

/// The messages of the file: (name, fields).
pub const MESSAGES: &[(&str, &[FieldSpec])] = &[
    ("Step", STEP_FIELDS),
    ("Episode", EPISODE_FIELDS),
    ("RunMetadata", RUN_METADATA_FIELDS),
];

/// `lowerCamelCase` as protoc writes `json_name`.
fn json_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.extend(c.to_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

fn message_descriptor(name: &str, fields: &[FieldSpec]) -> DescriptorProto {
    let mut oneofs = Vec::new();
    let field = fields
        .iter()
        .map(|s| {
            let oneof_index = s.optional.then(|| {
                // proto3 `optional` is a synthetic one-field oneof named `_<field>`.
                oneofs.push(OneofDescriptorProto {
                    name: Some(format!("_{}", s.name)),
                    options: None,
                });
                (oneofs.len() - 1) as i32
            });
            FieldDescriptorProto {
                name: Some(s.name.to_string()),
                number: Some(s.number),
                label: Some(if s.repeated {
                    Label::Repeated
                } else {
                    Label::Optional
                } as i32),
                r#type: Some(s.ty as i32),
                json_name: Some(json_name(s.name)),
                oneof_index,
                proto3_optional: s.optional.then_some(true),
                ..FieldDescriptorProto::default()
            }
        })
        .collect();
    DescriptorProto {
        name: Some(name.to_string()),
        field,
        oneof_decl: oneofs,
        ..DescriptorProto::default()
    }
}

/// `proto/rollout.proto` as a `FileDescriptorSet` (one file, no imports).
pub fn file_descriptor_set() -> FileDescriptorSet {
    FileDescriptorSet {
        file: vec![FileDescriptorProto {
            name: Some(FILE_NAME.to_string()),
            package: Some(PACKAGE.to_string()),
            message_type: MESSAGES
                .iter()
                .map(|(name, fields)| message_descriptor(name, fields))
                .collect(),
            syntax: Some("proto3".to_string()),
            ..FileDescriptorProto::default()
        }],
    }
}

/// The encoded [`file_descriptor_set`]: the schema data to write for a protobuf channel.
pub fn file_descriptor_set_bytes() -> Vec<u8> {
    file_descriptor_set().encode_to_vec()
}

/// JSON Schema of a `json` step message (schema encoding `jsonschema`, name
/// `riskcert.rollout.v1.Step`). The reader does not require it (a `json` channel may have
/// no schema); when present it must at least be a JSON object.
pub const STEP_JSON_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "riskcert.rollout.v1.Step",
  "type": "object",
  "required": ["episode", "t", "observation", "action", "reward", "terminated", "truncated"],
  "properties": {
    "episode": {"type": "integer", "minimum": 0},
    "t": {"type": "integer", "minimum": 0},
    "observation": {"type": "array", "items": {"type": "number"}, "minItems": 1},
    "action": {"type": "array", "items": {"type": "number"}},
    "reward": {"type": "number"},
    "terminated": {"type": "boolean"},
    "truncated": {"type": "boolean"}
  }
}"#;

/// JSON Schema of a `json` episode summary on `/rollout/episode`.
pub const EPISODE_JSON_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "riskcert.rollout.v1.Episode",
  "type": "object",
  "required": ["episode", "steps", "terminated", "truncated"],
  "properties": {
    "episode": {"type": "integer", "minimum": 0},
    "steps": {"type": "integer", "minimum": 1},
    "terminated": {"type": "boolean"},
    "truncated": {"type": "boolean"},
    "seed": {"type": ["integer", "null"]}
  }
}"#;

/// Why a channel's protobuf schema is not the expected message.
pub(crate) fn check_schema(
    data: &[u8],
    full_name: &str,
    expected: &[FieldSpec],
) -> Result<(), String> {
    let set = FileDescriptorSet::decode(data).map_err(|e| {
        format!("the schema data does not decode as a protobuf FileDescriptorSet ({e})")
    })?;
    let (package, name) = full_name.rsplit_once('.').unwrap_or(("", full_name));
    let message = set
        .file
        .iter()
        .filter(|file| file.package() == package)
        .flat_map(|file| &file.message_type)
        .find(|m| m.name() == name)
        .ok_or_else(|| {
            format!(
                "the schema's FileDescriptorSet ({} file(s)) defines no message `{full_name}`",
                set.file.len()
            )
        })?;
    for spec in expected {
        let Some(field) = message.field.iter().find(|d| d.number() == spec.number) else {
            return Err(format!(
                "`{full_name}` in the schema has no field number {} (`{}`); use proto/rollout.proto",
                spec.number, spec.name
            ));
        };
        let repeated = field.label() == Label::Repeated;
        if field.name() != spec.name || field.r#type() != spec.ty || repeated != spec.repeated {
            return Err(format!(
                "field {} of `{full_name}` in the schema is `{}{} {}`, expected `{}{} {}`; use proto/rollout.proto",
                spec.number,
                if repeated { "repeated " } else { "" },
                type_name(field.r#type()),
                field.name(),
                if spec.repeated { "repeated " } else { "" },
                type_name(spec.ty),
                spec.name,
            ));
        }
    }
    Ok(())
}

/// The `.proto` spelling of a scalar type.
pub fn type_name(ty: Type) -> &'static str {
    match ty {
        Type::Double => "double",
        Type::Float => "float",
        Type::Int64 => "int64",
        Type::Uint64 => "uint64",
        Type::Int32 => "int32",
        Type::Fixed64 => "fixed64",
        Type::Fixed32 => "fixed32",
        Type::Bool => "bool",
        Type::String => "string",
        Type::Group => "group",
        Type::Message => "message",
        Type::Bytes => "bytes",
        Type::Uint32 => "uint32",
        Type::Enum => "enum",
        Type::Sfixed32 => "sfixed32",
        Type::Sfixed64 => "sfixed64",
        Type::Sint32 => "sint32",
        Type::Sint64 => "sint64",
    }
}
