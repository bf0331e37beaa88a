//! [`Value`]: the typed values TraCI carries, each tagged on the wire by a type id byte.
//!
//! Encoding lives in [`super::codec`] ([`super::Writer::value`], [`super::Reader::value`]);
//! this file only holds the data and its typed accessors, which return an error naming
//! the expected and the actual type instead of panicking.

use super::constants::types;
use super::{Result, TraciError};

/// An RGBA colour (TraCI type 0x11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Color {
    /// Red.
    pub r: u8,
    /// Green.
    pub g: u8,
    /// Blue.
    pub b: u8,
    /// Alpha (255 = opaque).
    pub a: u8,
}

impl Color {
    /// An opaque colour.
    pub const fn rgb(r: u8, g: u8, b: u8) -> Self {
        Color { r, g, b, a: 255 }
    }
}

/// A typed TraCI value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// 0x01: x, y.
    Position2D(f64, f64),
    /// 0x03: x, y, z.
    Position3D(f64, f64, f64),
    /// 0x07.
    UByte(u8),
    /// 0x08.
    Byte(i8),
    /// 0x09.
    Int(i32),
    /// 0x0B.
    Double(f64),
    /// 0x0C.
    String(String),
    /// 0x0E.
    StringList(Vec<String>),
    /// 0x0F: typed items.
    Compound(Vec<Value>),
    /// 0x10.
    DoubleList(Vec<f64>),
    /// 0x11.
    Color(Color),
}

impl Value {
    /// The wire type id.
    pub fn type_id(&self) -> u8 {
        match self {
            Value::Position2D(..) => types::POSITION_2D,
            Value::Position3D(..) => types::POSITION_3D,
            Value::UByte(_) => types::UBYTE,
            Value::Byte(_) => types::BYTE,
            Value::Int(_) => types::INTEGER,
            Value::Double(_) => types::DOUBLE,
            Value::String(_) => types::STRING,
            Value::StringList(_) => types::STRINGLIST,
            Value::Compound(_) => types::COMPOUND,
            Value::DoubleList(_) => types::DOUBLELIST,
            Value::Color(_) => types::COLOR,
        }
    }

    /// A human-readable type name, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::Position2D(..) => "POSITION_2D",
            Value::Position3D(..) => "POSITION_3D",
            Value::UByte(_) => "UBYTE",
            Value::Byte(_) => "BYTE",
            Value::Int(_) => "INTEGER",
            Value::Double(_) => "DOUBLE",
            Value::String(_) => "STRING",
            Value::StringList(_) => "STRINGLIST",
            Value::Compound(_) => "COMPOUND",
            Value::DoubleList(_) => "DOUBLELIST",
            Value::Color(_) => "COLOR",
        }
    }

    fn wrong(&self, expected: &str) -> TraciError {
        TraciError::Malformed(format!(
            "expected a {expected} value, got {} ({self:?})",
            self.type_name()
        ))
    }

    /// The f64 of a DOUBLE.
    pub fn as_f64(&self) -> Result<f64> {
        match self {
            Value::Double(v) => Ok(*v),
            other => Err(other.wrong("DOUBLE")),
        }
    }

    /// The i32 of an INTEGER.
    pub fn as_i32(&self) -> Result<i32> {
        match self {
            Value::Int(v) => Ok(*v),
            other => Err(other.wrong("INTEGER")),
        }
    }

    /// The u8 of a UBYTE.
    pub fn as_u8(&self) -> Result<u8> {
        match self {
            Value::UByte(v) => Ok(*v),
            other => Err(other.wrong("UBYTE")),
        }
    }

    /// The i8 of a BYTE.
    pub fn as_i8(&self) -> Result<i8> {
        match self {
            Value::Byte(v) => Ok(*v),
            other => Err(other.wrong("BYTE")),
        }
    }

    /// The text of a STRING.
    pub fn as_str(&self) -> Result<&str> {
        match self {
            Value::String(v) => Ok(v),
            other => Err(other.wrong("STRING")),
        }
    }

    /// The text of a STRING, without copying.
    pub fn into_string(self) -> Result<String> {
        match self {
            Value::String(v) => Ok(v),
            other => Err(other.wrong("STRING")),
        }
    }

    /// The items of a STRINGLIST.
    pub fn as_string_list(&self) -> Result<&[String]> {
        match self {
            Value::StringList(v) => Ok(v),
            other => Err(other.wrong("STRINGLIST")),
        }
    }

    /// The items of a STRINGLIST, without copying.
    pub fn into_string_list(self) -> Result<Vec<String>> {
        match self {
            Value::StringList(v) => Ok(v),
            other => Err(other.wrong("STRINGLIST")),
        }
    }

    /// (x, y) of a POSITION_2D.
    pub fn as_position2d(&self) -> Result<(f64, f64)> {
        match self {
            Value::Position2D(x, y) => Ok((*x, *y)),
            other => Err(other.wrong("POSITION_2D")),
        }
    }

    /// (x, y, z) of a POSITION_3D.
    pub fn as_position3d(&self) -> Result<(f64, f64, f64)> {
        match self {
            Value::Position3D(x, y, z) => Ok((*x, *y, *z)),
            other => Err(other.wrong("POSITION_3D")),
        }
    }

    /// The items of a COMPOUND.
    pub fn as_compound(&self) -> Result<&[Value]> {
        match self {
            Value::Compound(v) => Ok(v),
            other => Err(other.wrong("COMPOUND")),
        }
    }

    /// The items of a DOUBLELIST.
    pub fn as_double_list(&self) -> Result<&[f64]> {
        match self {
            Value::DoubleList(v) => Ok(v),
            other => Err(other.wrong("DOUBLELIST")),
        }
    }

    /// The colour of a COLOR.
    pub fn as_color(&self) -> Result<Color> {
        match self {
            Value::Color(c) => Ok(*c),
            other => Err(other.wrong("COLOR")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accessors_return_the_value_or_name_both_types() {
        assert_eq!(Value::Double(1.5).as_f64().ok(), Some(1.5));
        assert_eq!(Value::Int(-3).as_i32().ok(), Some(-3));
        assert_eq!(
            Value::Position2D(1.0, 2.0).as_position2d().ok(),
            Some((1.0, 2.0))
        );
        let err = Value::Int(7).as_f64().err().map(|e| e.to_string());
        let err = err.unwrap_or_default();
        assert!(err.contains("DOUBLE") && err.contains("INTEGER"), "{err}");
        assert!(Value::String("a".into()).as_string_list().is_err());
        assert_eq!(
            Value::Color(Color::rgb(1, 2, 3)).as_color().ok(),
            Some(Color {
                r: 1,
                g: 2,
                b: 3,
                a: 255
            })
        );
    }
}
