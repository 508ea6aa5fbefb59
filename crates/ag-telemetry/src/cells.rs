//! A row-like struct as named, typed cells: a serde serializer that accepts a struct of plain
//! fields (numbers, strings, unit enum variants) and nothing else. It is what lets the CSV
//! writer, the FITS table and the log line all follow the struct's own fields and order.

use serde::ser::{self, Impossible, Serialize};

/// One field's value.
#[derive(Debug, Clone, PartialEq)]
pub enum Cell {
    /// An unsigned count.
    U64(u64),
    /// A signed integer.
    I64(i64),
    /// A real number (NaN = none).
    F64(f64),
    /// Text, or an enum variant's name.
    Str(String),
}

impl Cell {
    /// The value as a number (text is NaN).
    pub fn as_f64(&self) -> f64 {
        match self {
            Cell::U64(v) => *v as f64,
            Cell::I64(v) => *v as f64,
            Cell::F64(v) => *v,
            Cell::Str(_) => f64::NAN,
        }
    }

    /// The value as text (numbers in Rust's shortest form).
    pub fn text(&self) -> String {
        match self {
            Cell::U64(v) => v.to_string(),
            Cell::I64(v) => v.to_string(),
            Cell::F64(v) => v.to_string(),
            Cell::Str(s) => s.clone(),
        }
    }
}

/// A value that is not a flat struct of plain fields.
#[derive(Debug, thiserror::Error)]
#[error("cells: {0}")]
pub struct CellError(String);

impl ser::Error for CellError {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        CellError(msg.to_string())
    }
}

/// The fields of `value` (a struct) in declaration order, with their values.
pub fn cells<T: Serialize>(value: &T) -> Result<Vec<(&'static str, Cell)>, CellError> {
    value.serialize(StructSerializer)
}

struct StructSerializer;
struct FieldSerializer;

/// Collects the fields of one struct.
pub struct Fields(Vec<(&'static str, Cell)>);

fn only_structs<T>() -> Result<T, CellError> {
    Err(CellError("only a struct of plain fields can be flattened into cells".into()))
}

fn plain<T>() -> Result<T, CellError> {
    Err(CellError("a field must be a number, a string or a unit enum variant".into()))
}

macro_rules! refuse {
    ($($name:ident: $ty:ty),*) => {
        $(fn $name(self, _v: $ty) -> Result<Self::Ok, CellError> { only_structs() })*
    };
}

impl ser::Serializer for StructSerializer {
    type Ok = Vec<(&'static str, Cell)>;
    type Error = CellError;
    type SerializeSeq = Impossible<Self::Ok, CellError>;
    type SerializeTuple = Impossible<Self::Ok, CellError>;
    type SerializeTupleStruct = Impossible<Self::Ok, CellError>;
    type SerializeTupleVariant = Impossible<Self::Ok, CellError>;
    type SerializeMap = Impossible<Self::Ok, CellError>;
    type SerializeStruct = Fields;
    type SerializeStructVariant = Impossible<Self::Ok, CellError>;

    refuse!(serialize_bool: bool, serialize_i8: i8, serialize_i16: i16, serialize_i32: i32, serialize_i64: i64,
        serialize_u8: u8, serialize_u16: u16, serialize_u32: u32, serialize_u64: u64, serialize_f32: f32,
        serialize_f64: f64, serialize_char: char, serialize_str: &str, serialize_bytes: &[u8]);

    fn serialize_none(self) -> Result<Self::Ok, CellError> {
        only_structs()
    }
    fn serialize_some<T: ?Sized + Serialize>(self, _v: &T) -> Result<Self::Ok, CellError> {
        only_structs()
    }
    fn serialize_unit(self) -> Result<Self::Ok, CellError> {
        only_structs()
    }
    fn serialize_unit_struct(self, _n: &'static str) -> Result<Self::Ok, CellError> {
        only_structs()
    }
    fn serialize_unit_variant(self, _n: &'static str, _i: u32, _v: &'static str) -> Result<Self::Ok, CellError> {
        only_structs()
    }
    fn serialize_newtype_struct<T: ?Sized + Serialize>(self, _n: &'static str, v: &T) -> Result<Self::Ok, CellError> {
        v.serialize(self)
    }
    fn serialize_newtype_variant<T: ?Sized + Serialize>(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _value: &T,
    ) -> Result<Self::Ok, CellError> {
        only_structs()
    }
    fn serialize_seq(self, _len: Option<usize>) -> Result<Self::SerializeSeq, CellError> {
        only_structs()
    }
    fn serialize_tuple(self, _len: usize) -> Result<Self::SerializeTuple, CellError> {
        only_structs()
    }
    fn serialize_tuple_struct(self, _n: &'static str, _len: usize) -> Result<Self::SerializeTupleStruct, CellError> {
        only_structs()
    }
    fn serialize_tuple_variant(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _len: usize,
    ) -> Result<Self::SerializeTupleVariant, CellError> {
        only_structs()
    }
    fn serialize_map(self, _len: Option<usize>) -> Result<Self::SerializeMap, CellError> {
        only_structs()
    }
    fn serialize_struct(self, _n: &'static str, len: usize) -> Result<Self::SerializeStruct, CellError> {
        Ok(Fields(Vec::with_capacity(len)))
    }
    fn serialize_struct_variant(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _len: usize,
    ) -> Result<Self::SerializeStructVariant, CellError> {
        only_structs()
    }
}

impl ser::SerializeStruct for Fields {
    type Ok = Vec<(&'static str, Cell)>;
    type Error = CellError;

    fn serialize_field<T: ?Sized + Serialize>(&mut self, key: &'static str, value: &T) -> Result<(), CellError> {
        let cell = value.serialize(FieldSerializer).map_err(|e| CellError(format!("field {key}: {}", e.0)))?;
        self.0.push((key, cell));
        Ok(())
    }

    fn end(self) -> Result<Self::Ok, CellError> {
        Ok(self.0)
    }
}

impl ser::Serializer for FieldSerializer {
    type Ok = Cell;
    type Error = CellError;
    type SerializeSeq = Impossible<Cell, CellError>;
    type SerializeTuple = Impossible<Cell, CellError>;
    type SerializeTupleStruct = Impossible<Cell, CellError>;
    type SerializeTupleVariant = Impossible<Cell, CellError>;
    type SerializeMap = Impossible<Cell, CellError>;
    type SerializeStruct = Impossible<Cell, CellError>;
    type SerializeStructVariant = Impossible<Cell, CellError>;

    fn serialize_bool(self, v: bool) -> Result<Cell, CellError> {
        Ok(Cell::U64(v as u64))
    }
    fn serialize_i8(self, v: i8) -> Result<Cell, CellError> {
        Ok(Cell::I64(v.into()))
    }
    fn serialize_i16(self, v: i16) -> Result<Cell, CellError> {
        Ok(Cell::I64(v.into()))
    }
    fn serialize_i32(self, v: i32) -> Result<Cell, CellError> {
        Ok(Cell::I64(v.into()))
    }
    fn serialize_i64(self, v: i64) -> Result<Cell, CellError> {
        Ok(Cell::I64(v))
    }
    fn serialize_u8(self, v: u8) -> Result<Cell, CellError> {
        Ok(Cell::U64(v.into()))
    }
    fn serialize_u16(self, v: u16) -> Result<Cell, CellError> {
        Ok(Cell::U64(v.into()))
    }
    fn serialize_u32(self, v: u32) -> Result<Cell, CellError> {
        Ok(Cell::U64(v.into()))
    }
    fn serialize_u64(self, v: u64) -> Result<Cell, CellError> {
        Ok(Cell::U64(v))
    }
    fn serialize_f32(self, v: f32) -> Result<Cell, CellError> {
        Ok(Cell::F64(v.into()))
    }
    fn serialize_f64(self, v: f64) -> Result<Cell, CellError> {
        Ok(Cell::F64(v))
    }
    fn serialize_char(self, v: char) -> Result<Cell, CellError> {
        Ok(Cell::Str(v.to_string()))
    }
    fn serialize_str(self, v: &str) -> Result<Cell, CellError> {
        Ok(Cell::Str(v.to_string()))
    }
    fn serialize_bytes(self, _v: &[u8]) -> Result<Cell, CellError> {
        plain()
    }
    fn serialize_none(self) -> Result<Cell, CellError> {
        Ok(Cell::F64(f64::NAN))
    }
    fn serialize_some<T: ?Sized + Serialize>(self, v: &T) -> Result<Cell, CellError> {
        v.serialize(self)
    }
    fn serialize_unit(self) -> Result<Cell, CellError> {
        plain()
    }
    fn serialize_unit_struct(self, _n: &'static str) -> Result<Cell, CellError> {
        plain()
    }
    fn serialize_unit_variant(self, _n: &'static str, _i: u32, variant: &'static str) -> Result<Cell, CellError> {
        Ok(Cell::Str(variant.to_string()))
    }
    fn serialize_newtype_struct<T: ?Sized + Serialize>(self, _n: &'static str, v: &T) -> Result<Cell, CellError> {
        v.serialize(self)
    }
    fn serialize_newtype_variant<T: ?Sized + Serialize>(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _value: &T,
    ) -> Result<Cell, CellError> {
        plain()
    }
    fn serialize_seq(self, _len: Option<usize>) -> Result<Self::SerializeSeq, CellError> {
        plain()
    }
    fn serialize_tuple(self, _len: usize) -> Result<Self::SerializeTuple, CellError> {
        plain()
    }
    fn serialize_tuple_struct(self, _n: &'static str, _len: usize) -> Result<Self::SerializeTupleStruct, CellError> {
        plain()
    }
    fn serialize_tuple_variant(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _len: usize,
    ) -> Result<Self::SerializeTupleVariant, CellError> {
        plain()
    }
    fn serialize_map(self, _len: Option<usize>) -> Result<Self::SerializeMap, CellError> {
        plain()
    }
    fn serialize_struct(self, _n: &'static str, _len: usize) -> Result<Self::SerializeStruct, CellError> {
        plain()
    }
    fn serialize_struct_variant(
        self,
        _n: &'static str,
        _i: u32,
        _v: &'static str,
        _len: usize,
    ) -> Result<Self::SerializeStructVariant, CellError> {
        plain()
    }
}
