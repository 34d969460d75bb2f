//! A minimal, bounded unpickler for the `data.pkl` of a `torch.save`
//! checkpoint: it *interprets* the pickle opcodes a state_dict (and the
//! optimizer / scheduler dicts saved beside it) uses and builds plain data;
//! it never calls anything.
//!
//! Pickle is a stack machine whose `GLOBAL` + `REDUCE` opcodes call arbitrary
//! Python callables, which is why loading untrusted checkpoints with
//! `pickle` runs code. Here a `GLOBAL` is only a name; the allowlist
//! ([`Global::resolve`]) maps the few a state_dict needs to built-in meanings,
//! and any other name is refused with an error naming it — before anything
//! else happens:
//!
//! | global | meaning here |
//! |---|---|
//! | `collections.OrderedDict`, `collections.Counter` | a dict (`OrderedDict()` / `Counter(d)`) |
//! | `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, …)` | a tensor view of a storage |
//! | `torch._utils._rebuild_parameter(data, …)` | the tensor `data` |
//! | `torch.FloatStorage`, `DoubleStorage`, `HalfStorage`, `BFloat16Storage`, `LongStorage`, `IntStorage`, `ShortStorage`, `CharStorage`, `ByteStorage`, `BoolStorage` | a storage dtype, in a persistent id |
//!
//! Storages arrive through `BINPERSID` with the persistent id
//! `('storage', <dtype>, key, location, numel)`; their bytes are the archive
//! entry `data/<key>` (read by [`super`], the checkpoint reader).
//!
//! Opcodes: those of protocol 2 that build data (`PROTO MARK STOP POP POP_MARK
//! NONE NEWTRUE NEWFALSE BININT BININT1 BININT2 LONG1 BINFLOAT BINUNICODE
//! BINSTRING SHORT_BINSTRING EMPTY_TUPLE TUPLE TUPLE1-3 EMPTY_LIST LIST APPEND
//! APPENDS EMPTY_DICT DICT SETITEM SETITEMS BINPUT LONG_BINPUT BINGET
//! LONG_BINGET GLOBAL REDUCE BUILD BINPERSID`) plus the data opcodes of
//! protocols 3–4 (`FRAME MEMOIZE SHORT_BINUNICODE BINUNICODE8 BINBYTES
//! SHORT_BINBYTES STACK_GLOBAL`). Every other opcode (`INST`, `OBJ`, `NEWOBJ`,
//! `EXT*`, the text-mode protocol-0 forms, …) is refused by name.
//!
//! Bounds: every length read from the stream is checked against the bytes
//! left; containers live in one arena and the stack and memo hold indices
//! into it, so a `BINGET` never copies (no exponential blow-up from shared
//! references); every opcode consumes at least one byte, so the arena, the
//! stack and the memo hold at most as many items as the pickle has bytes;
//! what an opcode copies out of existing objects (REDUCE arguments, a
//! tensor's size and stride) is charged to a budget of 4 items per byte, so
//! a shared value is counted once per use.

use crate::error::{LayersError, Result};
use std::collections::HashMap;
use std::path::Path;

/// A pickled value: scalars inline, everything else an index into [`Pickle::objects`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Obj(usize),
}

/// The element type of a torch storage, from its `torch.*Storage` class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageDtype {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            StorageDtype::F64 | StorageDtype::I64 => 8,
            StorageDtype::F32 | StorageDtype::I32 => 4,
            StorageDtype::F16 | StorageDtype::BF16 | StorageDtype::I16 => 2,
            StorageDtype::I8 | StorageDtype::U8 | StorageDtype::Bool => 1,
        }
    }
}

/// An allowlisted global (see the module table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Global {
    OrderedDict,
    Counter,
    RebuildTensorV2,
    RebuildParameter,
    Storage(StorageDtype),
}

impl Global {
    /// The meaning of `module.name`, or `None` when it is not allowed.
    pub fn resolve(module: &str, name: &str) -> Option<Global> {
        Some(match (module, name) {
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("collections", "Counter") => Global::Counter,
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch", storage) => Global::Storage(match storage {
                "FloatStorage" => StorageDtype::F32,
                "DoubleStorage" => StorageDtype::F64,
                "HalfStorage" => StorageDtype::F16,
                "BFloat16Storage" => StorageDtype::BF16,
                "LongStorage" => StorageDtype::I64,
                "IntStorage" => StorageDtype::I32,
                "ShortStorage" => StorageDtype::I16,
                "CharStorage" => StorageDtype::I8,
                "ByteStorage" => StorageDtype::U8,
                "BoolStorage" => StorageDtype::Bool,
                _ => return None,
            }),
            _ => return None,
        })
    }
}

/// The allowlist, for error messages.
pub const ALLOWED_GLOBALS: &str = "collections.OrderedDict, collections.Counter, \
    torch._utils._rebuild_tensor_v2, torch._utils._rebuild_parameter, torch.<dtype>Storage";

/// A storage reference from a persistent id.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    pub dtype: StorageDtype,
    /// The archive entry name under `data/`.
    pub key: String,
    /// Number of elements.
    pub numel: u64,
}

/// A strided view of a storage (`_rebuild_tensor_v2`).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage: StorageRef,
    /// In elements.
    pub offset: u64,
    pub shape: Vec<u64>,
    /// In elements.
    pub stride: Vec<u64>,
}

/// A container or string in the arena.
#[derive(Debug, Clone, PartialEq)]
pub enum Object {
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// A dict, `OrderedDict` or `Counter`: items in insertion order.
    Dict(Vec<(Value, Value)>),
    Global(Global),
    Storage(StorageRef),
    Tensor(TensorRef),
}

/// The result of unpickling: the root value and the arena it points into.
#[derive(Debug, Clone, PartialEq)]
pub struct Pickle {
    pub root: Value,
    pub objects: Vec<Object>,
}

impl Pickle {
    /// The object `v` refers to, if it is not a scalar.
    pub fn object(&self, v: Value) -> Option<&Object> {
        match v {
            Value::Obj(i) => self.objects.get(i),
            _ => None,
        }
    }

    /// The string `v` holds.
    pub fn str(&self, v: Value) -> Option<&str> {
        match self.object(v) {
            Some(Object::Str(s)) => Some(s),
            _ => None,
        }
    }

    /// The items of the dict `v`.
    pub fn dict(&self, v: Value) -> Option<&[(Value, Value)]> {
        match self.object(v) {
            Some(Object::Dict(items)) => Some(items),
            _ => None,
        }
    }

    /// The value under string key `key` of dict `v`.
    pub fn get(&self, v: Value, key: &str) -> Option<Value> {
        self.dict(v)?
            .iter()
            .find(|(k, _)| self.str(*k) == Some(key))
            .map(|(_, v)| *v)
    }

    /// A short description of `v`'s type, for errors.
    pub fn type_name(&self, v: Value) -> &'static str {
        match v {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Obj(_) => match self.object(v) {
                Some(Object::Str(_)) => "str",
                Some(Object::Bytes(_)) => "bytes",
                Some(Object::Tuple(_)) => "tuple",
                Some(Object::List(_)) => "list",
                Some(Object::Dict(_)) => "dict",
                Some(Object::Global(_)) => "global",
                Some(Object::Storage(_)) => "storage",
                Some(Object::Tensor(_)) => "tensor",
                None => "?",
            },
        }
    }
}

struct Machine<'a> {
    path: &'a Path,
    entry: &'a str,
    data: &'a [u8],
    pos: usize,
    /// Byte offset of the opcode being executed, for errors.
    op_at: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u64, Value>,
    objects: Vec<Object>,
    /// Per dict object: string key -> item position.
    dict_index: HashMap<usize, HashMap<String, usize>>,
    /// Items copied out of existing objects so far (REDUCE arguments,
    /// tensor sizes and strides, persistent ids), against [`Machine::copy_budget`].
    copied: usize,
}

impl Machine<'_> {
    fn err(&self, msg: impl Into<String>) -> LayersError {
        LayersError::parse(
            self.path,
            format!("{} byte {}", self.entry, self.op_at),
            msg.into(),
        )
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&[u8]> {
        let left = self.data.len() - self.pos;
        if n > left {
            return Err(self.err(format!(
                "{what} needs {n} bytes but only {left} are left (truncated pickle)"
            )));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn uint(&mut self, n: usize, what: &str) -> Result<u64> {
        let b = self.take(n, what)?;
        Ok(b.iter().rev().fold(0u64, |acc, &x| (acc << 8) | x as u64))
    }

    fn length(&mut self, n: usize, what: &str) -> Result<usize> {
        let len = self.uint(n, what)?;
        usize::try_from(len).map_err(|_| self.err(format!("{what} of {len} bytes")))
    }

    fn line(&mut self, what: &str) -> Result<String> {
        let rest = &self.data[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.err(format!("{what}: no terminating newline")))?;
        let text = std::str::from_utf8(&rest[..end])
            .map_err(|_| self.err(format!("{what} is not UTF-8")))?
            .to_string();
        self.pos += end + 1;
        Ok(text)
    }

    /// The most items the machine may copy out of existing objects: a
    /// memoised tuple reused by `BINGET` costs one byte per use but its whole
    /// length per copy, so without this a 20 MB pickle can ask for gigabytes
    /// (a 1M-int size tuple under a thousand tensors). Real checkpoints copy
    /// a few items per tensor, far below their byte count.
    fn copy_budget(&self) -> usize {
        self.data.len().saturating_mul(4).saturating_add(1 << 16)
    }

    /// Counts `n` copied items against [`Machine::copy_budget`].
    fn charge_copy(&mut self, n: usize, what: &str) -> Result<()> {
        self.copied = self.copied.saturating_add(n);
        if self.copied > self.copy_budget() {
            return Err(self.err(format!(
                "{what}: the objects built from shared (memoised) values would copy more than \
                 {} items, 4 per byte of the pickle (a hostile or corrupt file)",
                self.copy_budget()
            )));
        }
        Ok(())
    }

    fn new_obj(&mut self, o: Object) -> Value {
        self.objects.push(o);
        Value::Obj(self.objects.len() - 1)
    }

    fn pop(&mut self) -> Result<Value> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("stack underflow (malformed pickle)"));
        }
        self.stack
            .pop()
            .ok_or_else(|| self.err("stack underflow (malformed pickle)"))
    }

    fn top(&self) -> Result<Value> {
        self.stack
            .last()
            .copied()
            .ok_or_else(|| self.err("stack underflow (malformed pickle)"))
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let mark = self
            .marks
            .pop()
            .ok_or_else(|| self.err("no MARK on the stack (malformed pickle)"))?;
        Ok(self.stack.split_off(mark))
    }

    fn push_str(&mut self, bytes: Vec<u8>, what: &str) -> Result<()> {
        let s = String::from_utf8(bytes).map_err(|_| self.err(format!("{what} is not UTF-8")))?;
        let v = self.new_obj(Object::Str(s));
        self.stack.push(v);
        Ok(())
    }

    fn obj_mut(&mut self, v: Value) -> Option<&mut Object> {
        match v {
            Value::Obj(i) => self.objects.get_mut(i),
            _ => None,
        }
    }

    fn str_of(&self, v: Value) -> Option<&str> {
        match v {
            Value::Obj(i) => match self.objects.get(i) {
                Some(Object::Str(s)) => Some(s),
                _ => None,
            },
            _ => None,
        }
    }

    fn global(&mut self, module: &str, name: &str) -> Result<()> {
        let g = Global::resolve(module, name).ok_or_else(|| {
            self.err(format!(
                "global `{module}.{name}` is not allowed: a state_dict needs only {ALLOWED_GLOBALS}; \
                 the checkpoint is refused and nothing in it was executed"
            ))
        })?;
        let v = self.new_obj(Object::Global(g));
        self.stack.push(v);
        Ok(())
    }

    fn set_items(&mut self, target: Value, items: Vec<Value>) -> Result<()> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err("SETITEMS with an odd number of items"));
        }
        // Python semantics: a repeated key replaces the value in place. Only
        // string keys (what state_dicts use) are de-duplicated; the index per
        // dict persists, so n SETITEMs cost O(n).
        let Value::Obj(id) = target else {
            return Err(self.err("SETITEM on something that is not a dict"));
        };
        let keys: Vec<Option<String>> = items
            .chunks_exact(2)
            .map(|kv| self.str_of(kv[0]).map(str::to_string))
            .collect();
        let mut index = self.dict_index.remove(&id).unwrap_or_default();
        let Some(Object::Dict(dict)) = self.objects.get_mut(id) else {
            return Err(self.err("SETITEM on something that is not a dict"));
        };
        for (kv, key) in items.chunks_exact(2).zip(keys) {
            match key.as_ref().and_then(|k| index.get(k)) {
                Some(&i) => dict[i].1 = kv[1],
                None => {
                    if let Some(k) = key {
                        index.insert(k, dict.len());
                    }
                    dict.push((kv[0], kv[1]));
                }
            }
        }
        self.dict_index.insert(id, index);
        Ok(())
    }

    fn int_arg(&self, v: Value, what: &str) -> Result<u64> {
        match v {
            Value::Int(i) if i >= 0 => Ok(i as u64),
            Value::Bool(b) => Ok(b as u64),
            _ => Err(self.err(format!("{what}: expected a non-negative int"))),
        }
    }

    fn int_tuple(&self, v: Value, what: &str) -> Result<Vec<u64>> {
        let Value::Obj(i) = v else {
            return Err(self.err(format!("{what}: expected a tuple of ints")));
        };
        let Some(Object::Tuple(items)) = self.objects.get(i) else {
            return Err(self.err(format!("{what}: expected a tuple of ints")));
        };
        items.iter().map(|&x| self.int_arg(x, what)).collect()
    }

    fn reduce(&mut self, callable: Value, args: Value) -> Result<Value> {
        let g = match self.obj_mut(callable) {
            Some(Object::Global(g)) => *g,
            _ => return Err(self.err("REDUCE on something that is not an allowed global")),
        };
        let args: Vec<Value> = match self.obj_mut(args) {
            Some(Object::Tuple(a)) => a.clone(),
            _ => return Err(self.err("REDUCE arguments are not a tuple")),
        };
        self.charge_copy(args.len(), "REDUCE")?;
        match g {
            Global::OrderedDict => {
                if !args.is_empty() {
                    return Err(self.err(
                        "OrderedDict(...) with arguments (torch pickles OrderedDict() then SETITEMS)",
                    ));
                }
                Ok(self.new_obj(Object::Dict(Vec::new())))
            }
            // Counter(d): read-only use, so the dict itself stands for the copy.
            Global::Counter => match args.as_slice() {
                [] => Ok(self.new_obj(Object::Dict(Vec::new()))),
                [d] if matches!(self.obj_mut(*d), Some(Object::Dict(_))) => Ok(*d),
                _ => Err(self.err("Counter(...) expects no argument or one dict")),
            },
            Global::RebuildParameter => match args.first() {
                Some(&t) if matches!(self.obj_mut(t), Some(Object::Tensor(_))) => Ok(t),
                _ => Err(self.err("_rebuild_parameter expects a tensor as first argument")),
            },
            Global::RebuildTensorV2 => {
                if args.len() < 4 {
                    return Err(self.err(format!(
                        "_rebuild_tensor_v2 expects (storage, offset, size, stride, ...), got {} arguments",
                        args.len()
                    )));
                }
                let storage = match self.obj_mut(args[0]) {
                    Some(Object::Storage(s)) => s.clone(),
                    _ => {
                        return Err(
                            self.err("_rebuild_tensor_v2: the first argument is not a storage")
                        )
                    }
                };
                let offset = self.int_arg(args[1], "_rebuild_tensor_v2 storage offset")?;
                let shape = self.int_tuple(args[2], "_rebuild_tensor_v2 size")?;
                let stride = self.int_tuple(args[3], "_rebuild_tensor_v2 stride")?;
                self.charge_copy(
                    shape.len() + stride.len() + storage.key.len(),
                    "_rebuild_tensor_v2",
                )?;
                if shape.len() != stride.len() {
                    return Err(self.err(format!(
                        "_rebuild_tensor_v2: size has {} dims but stride {}",
                        shape.len(),
                        stride.len()
                    )));
                }
                Ok(self.new_obj(Object::Tensor(TensorRef {
                    storage,
                    offset,
                    shape,
                    stride,
                })))
            }
            Global::Storage(_) => {
                Err(self.err("a storage class is only valid inside a persistent id"))
            }
        }
    }

    fn persistent_load(&mut self, pid: Value) -> Result<Value> {
        let items = match self.obj_mut(pid) {
            Some(Object::Tuple(t)) => t.clone(),
            _ => return Err(self.err("persistent id is not a tuple")),
        };
        self.charge_copy(items.len(), "BINPERSID")?;
        let bad =
            || "expected the persistent id ('storage', torch.<dtype>Storage, key, location, numel)";
        if items.len() != 5 || self.str_of(items[0]) != Some("storage") {
            return Err(self.err(bad()));
        }
        let dtype = match self.obj_mut(items[1]) {
            Some(Object::Global(Global::Storage(d))) => *d,
            _ => return Err(self.err(bad())),
        };
        let key = self
            .str_of(items[2])
            .ok_or_else(|| self.err(bad()))?
            .to_string();
        let numel = self.int_arg(items[4], "storage numel")?;
        Ok(self.new_obj(Object::Storage(StorageRef { dtype, key, numel })))
    }

    fn run(&mut self) -> Result<Value> {
        loop {
            self.op_at = self.pos;
            let op = self.take(1, "an opcode")?[0];
            match op {
                0x80 => {
                    let proto = self.take(1, "PROTO")?[0];
                    if !(2..=5).contains(&proto) {
                        return Err(self.err(format!("pickle protocol {proto} (expected 2 to 5)")));
                    }
                }
                0x95 => {
                    self.take(8, "FRAME")?;
                }
                b'.' => return self.pop(),
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = self.uint(4, "BININT")? as u32 as i32;
                    self.stack.push(Value::Int(v as i64));
                }
                b'K' => {
                    let v = self.uint(1, "BININT1")?;
                    self.stack.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = self.uint(2, "BININT2")?;
                    self.stack.push(Value::Int(v as i64));
                }
                0x8a => {
                    let n = self.length(1, "LONG1")?;
                    if n > 8 {
                        return Err(
                            self.err(format!("LONG1 integer of {n} bytes (more than 64 bits)"))
                        );
                    }
                    let b = self.take(n, "LONG1")?;
                    let mut v: i64 = 0;
                    for (k, &x) in b.iter().enumerate() {
                        v |= (x as i64) << (8 * k);
                    }
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n); // two's complement sign
                    }
                    self.stack.push(Value::Int(v));
                }
                b'G' => {
                    let b = self.take(8, "BINFLOAT")?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    self.stack.push(Value::Float(f64::from_be_bytes(a)));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => 4,
                        0x8c => 1,
                        _ => 8,
                    };
                    let len = self.length(n, "a string length")?;
                    let bytes = self.take(len, "a string")?.to_vec();
                    self.push_str(bytes, "a unicode string")?;
                }
                b'T' | b'U' => {
                    // Python 2 `str`: bytes, read as Latin-1 text.
                    let len = self.length(if op == b'T' { 4 } else { 1 }, "a string length")?;
                    let s: String = self
                        .take(len, "a string")?
                        .iter()
                        .map(|&b| b as char)
                        .collect();
                    let v = self.new_obj(Object::Str(s));
                    self.stack.push(v);
                }
                b'B' | b'C' => {
                    let len = self.length(if op == b'B' { 4 } else { 1 }, "a bytes length")?;
                    let bytes = self.take(len, "bytes")?.to_vec();
                    let v = self.new_obj(Object::Bytes(bytes));
                    self.stack.push(v);
                }
                b')' => {
                    let v = self.new_obj(Object::Tuple(Vec::new()));
                    self.stack.push(v);
                }
                b't' => {
                    let items = self.pop_mark()?;
                    let v = self.new_obj(Object::Tuple(items));
                    self.stack.push(v);
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    let v = self.new_obj(Object::Tuple(items));
                    self.stack.push(v);
                }
                b']' => {
                    let v = self.new_obj(Object::List(Vec::new()));
                    self.stack.push(v);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = self.new_obj(Object::List(items));
                    self.stack.push(v);
                }
                b'a' | b'e' => {
                    let items = if op == b'a' {
                        vec![self.pop()?]
                    } else {
                        self.pop_mark()?
                    };
                    let target = self.top()?;
                    match self.obj_mut(target) {
                        Some(Object::List(list)) => list.extend(items),
                        _ => return Err(self.err("APPEND on something that is not a list")),
                    }
                }
                b'}' => {
                    let v = self.new_obj(Object::Dict(Vec::new()));
                    self.stack.push(v);
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let v = self.new_obj(Object::Dict(Vec::new()));
                    self.set_items(v, items)?;
                    self.stack.push(v);
                }
                b's' => {
                    let value = self.pop()?;
                    let key = self.pop()?;
                    let target = self.top()?;
                    self.set_items(target, vec![key, value])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let target = self.top()?;
                    self.set_items(target, items)?;
                }
                b'q' | b'r' | 0x94 => {
                    let index = match op {
                        b'q' => self.uint(1, "BINPUT")?,
                        b'r' => self.uint(4, "LONG_BINPUT")?,
                        _ => self.memo.len() as u64,
                    };
                    let v = self.top()?;
                    self.memo.insert(index, v);
                }
                b'h' | b'j' => {
                    let index = self.uint(if op == b'h' { 1 } else { 4 }, "BINGET")?;
                    let v = *self
                        .memo
                        .get(&index)
                        .ok_or_else(|| self.err(format!("BINGET of memo {index}, never stored")))?;
                    self.stack.push(v);
                }
                b'c' => {
                    let module = self.line("GLOBAL module")?;
                    let name = self.line("GLOBAL name")?;
                    self.global(&module, &name)?;
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (self.str_of(module), self.str_of(name)) else {
                        return Err(self.err("STACK_GLOBAL needs two strings"));
                    };
                    let (m, n) = (m.to_string(), n.to_string());
                    self.global(&m, &n)?;
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.reduce(callable, args)?;
                    self.stack.push(v);
                }
                b'b' => {
                    // BUILD: only the `_metadata` attribute torch sets on a
                    // state_dict (an OrderedDict); it is not needed, so dropped.
                    let _state = self.pop()?;
                    let target = self.top()?;
                    if !matches!(self.obj_mut(target), Some(Object::Dict(_))) {
                        return Err(
                            self.err("BUILD (set attributes) on something that is not a dict")
                        );
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent_load(pid)?;
                    self.stack.push(v);
                }
                other => {
                    return Err(self.err(format!(
                        "opcode {} is not supported: only the opcodes that build plain data are \
                         interpreted (the checkpoint is refused)",
                        opcode_name(other)
                    )))
                }
            }
        }
    }
}

fn opcode_name(op: u8) -> String {
    let name = match op {
        b'i' => "INST",
        b'o' => "OBJ",
        0x81 => "NEWOBJ",
        0x92 => "NEWOBJ_EX",
        0x82..=0x84 => "EXT",
        b'P' => "PERSID",
        b'I' => "INT",
        b'L' => "LONG",
        b'F' => "FLOAT",
        b'S' => "STRING",
        b'V' => "UNICODE",
        b'p' => "PUT",
        b'g' => "GET",
        b'2' => "DUP",
        0x8b => "LONG4",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => "",
    };
    if name.is_empty() {
        format!("0x{op:02x}")
    } else {
        format!("{name} (0x{op:02x})")
    }
}

/// Interprets `data` (the pickle stored as archive entry `entry` of `path`).
pub fn unpickle(path: &Path, entry: &str, data: &[u8]) -> Result<Pickle> {
    let mut m = Machine {
        path,
        entry,
        data,
        pos: 0,
        op_at: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        copied: 0,
        objects: Vec::new(),
        dict_index: HashMap::new(),
    };
    let root = m.run()?;
    Ok(Pickle {
        root,
        objects: m.objects,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(bytes: &[u8]) -> Result<Pickle> {
        unpickle(Path::new("t.ckpt"), "data.pkl", bytes)
    }

    #[test]
    fn builds_a_dict_of_scalars_and_strings() {
        // {'a': 1, 'b': [2.5, None, True], 'c': -3}  (protocol 2, hand-assembled)
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'('];
        p.extend([b'X', 1, 0, 0, 0, b'a', b'K', 1]);
        p.extend([b'X', 1, 0, 0, 0, b'b', b']', b'(', b'G']);
        p.extend(2.5f64.to_be_bytes());
        p.extend([b'N', 0x88, b'e']);
        p.extend([b'X', 1, 0, 0, 0, b'c', 0x8a, 1, 0xfd, b'u', b'.']);
        let pk = run(&p).unwrap();
        assert_eq!(pk.get(pk.root, "a"), Some(Value::Int(1)));
        assert_eq!(pk.get(pk.root, "c"), Some(Value::Int(-3)));
        let b = pk.get(pk.root, "b").unwrap();
        assert_eq!(
            pk.object(b),
            Some(&Object::List(vec![
                Value::Float(2.5),
                Value::None,
                Value::Bool(true)
            ]))
        );
    }

    #[test]
    fn refuses_globals_outside_the_allowlist_by_name() {
        let p = b"\x80\x02cposix\nsystem\nq\x00X\x02\x00\x00\x00lsq\x01\x85R.";
        let e = run(p).unwrap_err().to_string();
        assert!(e.contains("`posix.system` is not allowed"), "{e}");
        let p = b"\x80\x02cbuiltins\neval\n.";
        assert!(run(p).unwrap_err().to_string().contains("builtins.eval"));
    }

    #[test]
    fn malformed_streams_are_errors() {
        assert!(run(b"").is_err()); // no opcode
        assert!(run(b"\x80\x02X\xff\xff\xff\x7f").is_err()); // string longer than the data
        assert!(run(b"\x80\x02h\x05.").is_err()); // memo never stored
        assert!(run(b"\x80\x02u.").is_err()); // no mark
        assert!(run(b"\x80\x02.").is_err()); // empty stack at STOP
        let e = run(b"\x80\x02\x81.").unwrap_err().to_string();
        assert!(e.contains("NEWOBJ"), "{e}");
        assert!(run(b"\x80\x02(\x85.").is_err()); // TUPLE1 across a mark
    }

    #[test]
    fn a_memoised_size_tuple_reused_by_many_tensors_is_refused_by_the_copy_budget() {
        // One 50,000-dim size tuple, memoised, then 100 tensors that each
        // name it as size and stride: 100 kB of pickle asking for 100 copies
        // of 100,000 items (a thousand times that is a 20 MB pickle asking
        // for gigabytes).
        let mut p = vec![0x80, 2];
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\nq\x01");
        p.extend(b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000");
        p.extend(b"X\x03\x00\x00\x00cpuK\x01tQq\x02(");
        for _ in 0..50_000 {
            p.extend(b"K\x01");
        }
        p.extend(b"tq\x03");
        for _ in 0..100 {
            p.extend(b"h\x01(h\x02K\x00h\x03h\x03tR0");
        }
        p.extend(b"N.");
        let e = run(&p).unwrap_err().to_string();
        assert!(
            e.contains("_rebuild_tensor_v2: the objects built from shared"),
            "{e}"
        );
        // Three tensors fit the budget (14 bytes per tensor, then `N.`).
        let three = p.len() - 2 - 97 * 14;
        let mut q = p[..three].to_vec();
        q.extend(b"N.");
        assert!(run(&q).is_ok(), "{:?}", run(&q).err());
    }

    #[test]
    fn shared_references_do_not_copy() {
        // t = (); then 200 times: t = (t, t) via memo; the arena grows linearly.
        let mut p = vec![0x80, 2, b')', b'q', 0];
        for _ in 0..200 {
            p.extend([b'0', b'h', 0, b'h', 0, 0x86, b'q', 0]);
        }
        p.push(b'.');
        // The first POP removes the initial tuple after memoising it.
        let pk = run(&p[..]).unwrap();
        assert!(pk.objects.len() <= 202);
    }
}
