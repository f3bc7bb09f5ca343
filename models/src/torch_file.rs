//! Reader of PyTorch state-dict files (`torch.save(model.state_dict(), path)`, the zip format of
//! torch ≥ 1.6) without Python.
//!
//! libtorch's own reader (`torch::jit::_load_parameters`, tch's `Tensor::loadz_multi`) refuses
//! the `OrderedDict` a state dict pickles to (with its `_metadata` attribute: "Expected
//! GenericDict but got None"), so this module reads the archive itself: a zip of stored (not
//! compressed) entries, `ARCHIVE/data.pkl` (pickle protocol 2) and one `ARCHIVE/data/KEY` entry per
//! tensor storage, little-endian. The unpickler understands exactly what a state dict needs:
//! dicts, tuples, lists, scalars and strings, `collections.OrderedDict`,
//! `torch._utils._rebuild_tensor_v2` / `_rebuild_parameter` and typed storages as persistent ids;
//! any other global is refused by name (a whole pickled model, for instance).

use std::collections::BTreeMap;

use tch::{Kind, Tensor};

/// Why a file cannot be read; the caller adds the file's name.
pub type Error = String;

struct Entry {
    method: u16,
    size: u64,
    offset: u64,
}

fn u16_at(b: &[u8], at: usize) -> Result<u16, Error> {
    b.get(at..at + 2)
        .map(|s| u16::from_le_bytes([s[0], s[1]]))
        .ok_or_else(|| "truncated zip structure".to_string())
}

fn u32_at(b: &[u8], at: usize) -> Result<u32, Error> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        .ok_or_else(|| "truncated zip structure".to_string())
}

fn u64_at(b: &[u8], at: usize) -> Result<u64, Error> {
    b.get(at..at + 8)
        .map(|s| u64::from_le_bytes(s.try_into().expect("8 bytes")))
        .ok_or_else(|| "truncated zip structure".to_string())
}

/// The entries of a zip archive (zip64 included), by name.
fn zip_entries(b: &[u8]) -> Result<BTreeMap<String, Entry>, Error> {
    let lowest = b.len().saturating_sub(22 + 65_535);
    let eocd = (lowest..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..].starts_with(&[0x50, 0x4b, 0x05, 0x06]))
        .ok_or("not a zip archive (the zip format of torch >= 1.6; older torch.save files are not supported)")?;
    let mut count = u16_at(b, eocd + 10)? as u64;
    let mut cd = u32_at(b, eocd + 16)? as u64;
    if count == 0xffff || cd == 0xffff_ffff {
        let loc = eocd.checked_sub(20).ok_or("truncated zip64 locator")?;
        if u32_at(b, loc)? != 0x0706_4b50 {
            return Err("missing zip64 locator".into());
        }
        let z = u64_at(b, loc + 8)? as usize;
        if u32_at(b, z)? != 0x0606_4b50 {
            return Err("missing zip64 end of central directory".into());
        }
        count = u64_at(b, z + 32)?;
        cd = u64_at(b, z + 48)?;
    }
    let mut out = BTreeMap::new();
    let mut at = cd as usize;
    for _ in 0..count {
        if u32_at(b, at)? != 0x0201_4b50 {
            return Err("corrupt zip central directory".into());
        }
        let method = u16_at(b, at + 10)?;
        let mut size = u32_at(b, at + 20)? as u64;
        let usize_ = u32_at(b, at + 24)? as u64;
        let (n, e, c) = (
            u16_at(b, at + 28)? as usize,
            u16_at(b, at + 30)? as usize,
            u16_at(b, at + 32)? as usize,
        );
        let mut offset = u32_at(b, at + 42)? as u64;
        let name = String::from_utf8_lossy(b.get(at + 46..at + 46 + n).ok_or("truncated name")?)
            .into_owned();
        // zip64 extra field: the saturated values, in the order uncompressed, compressed, offset.
        let extra = b
            .get(at + 46 + n..at + 46 + n + e)
            .ok_or("truncated extra")?;
        let mut x = 0;
        while x + 4 <= extra.len() {
            let (id, len) = (u16_at(extra, x)?, u16_at(extra, x + 2)? as usize);
            if id == 1 {
                let mut p = x + 4;
                if usize_ == 0xffff_ffff {
                    p += 8;
                }
                if size == 0xffff_ffff {
                    size = u64_at(extra, p)?;
                    p += 8;
                }
                if offset == 0xffff_ffff {
                    offset = u64_at(extra, p)?;
                }
            }
            x += 4 + len;
        }
        out.insert(
            name,
            Entry {
                method,
                size,
                offset,
            },
        );
        at += 46 + n + e + c;
    }
    Ok(out)
}

fn entry_data<'a>(b: &'a [u8], name: &str, e: &Entry) -> Result<&'a [u8], Error> {
    if e.method != 0 {
        return Err(format!(
            "{name} is compressed (method {}); torch.save stores entries uncompressed",
            e.method
        ));
    }
    let at = e.offset as usize;
    if u32_at(b, at)? != 0x0403_4b50 {
        return Err(format!("{name}: corrupt local header"));
    }
    let start = at + 30 + u16_at(b, at + 26)? as usize + u16_at(b, at + 28)? as usize;
    b.get(start..start + e.size as usize)
        .ok_or_else(|| format!("{name}: truncated"))
}

/// Pickle values (only what state dicts hold; scalars are kept but never read).
#[allow(dead_code)]
#[derive(Debug, Clone)]
enum V {
    Mark,
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<V>),
    List(Vec<V>),
    Dict(Vec<(V, V)>),
    Global(String),
    Storage { kind: Kind, key: String },
    Tensor(usize),
}

fn storage_kind(class: &str) -> Result<Kind, Error> {
    Ok(match class {
        "torch.FloatStorage" => Kind::Float,
        "torch.DoubleStorage" => Kind::Double,
        "torch.HalfStorage" => Kind::Half,
        "torch.BFloat16Storage" => Kind::BFloat16,
        "torch.LongStorage" => Kind::Int64,
        "torch.IntStorage" => Kind::Int,
        "torch.ShortStorage" => Kind::Int16,
        "torch.CharStorage" => Kind::Int8,
        "torch.ByteStorage" => Kind::Uint8,
        "torch.BoolStorage" => Kind::Bool,
        other => return Err(format!("unsupported storage type {other}")),
    })
}

fn ints(v: &V, what: &str) -> Result<Vec<i64>, Error> {
    match v {
        V::Tuple(items) | V::List(items) => items
            .iter()
            .map(|i| match i {
                V::Int(n) => Ok(*n),
                _ => Err(format!("{what}: not an integer")),
            })
            .collect(),
        _ => Err(format!("{what}: not a tuple of integers")),
    }
}

/// Reads the named tensors of a state-dict file's bytes.
pub fn read_state_dict(bytes: &[u8]) -> Result<Vec<(String, Tensor)>, Error> {
    let entries = zip_entries(bytes)?;
    let (pkl_name, pkl) = entries
        .iter()
        .find(|(n, _)| n.ends_with("/data.pkl") || n.as_str() == "data.pkl")
        .ok_or("the archive has no data.pkl (not a torch.save file)")?;
    let prefix = pkl_name
        .strip_suffix("data.pkl")
        .unwrap_or_default()
        .to_string();
    if let Some(e) = entries.get(&format!("{prefix}byteorder")) {
        let order = entry_data(bytes, "byteorder", e)?;
        if order != b"little" {
            return Err("big-endian storages are not supported".into());
        }
    }
    let code = entry_data(bytes, pkl_name, pkl)?;
    let mut storages: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut tensors: Vec<Tensor> = Vec::new();
    let mut storage = |kind: Kind, key: &str| -> Result<Tensor, Error> {
        if let Some(t) = storages.get(key) {
            return Ok(t.shallow_clone());
        }
        let name = format!("{prefix}data/{key}");
        let e = entries
            .get(&name)
            .ok_or_else(|| format!("storage {key} is missing from the archive"))?;
        let data = entry_data(bytes, &name, e)?;
        let elem = kind.elt_size_in_bytes();
        if data.len() % elem != 0 {
            return Err(format!(
                "storage {key}: {} bytes is not a whole number of elements",
                data.len()
            ));
        }
        let t = Tensor::f_from_data_size(data, &[(data.len() / elem) as i64], kind)
            .map_err(|e| format!("storage {key}: {e}"))?;
        storages.insert(key.to_string(), t.shallow_clone());
        Ok(t)
    };

    let mut stack: Vec<V> = Vec::new();
    let mut memo: BTreeMap<u32, V> = BTreeMap::new();
    let mut i = 0usize;
    let take = |i: &mut usize, n: usize| -> Result<&[u8], Error> {
        let s = code.get(*i..*i + n).ok_or("truncated pickle")?;
        *i += n;
        Ok(s)
    };
    let pop = |stack: &mut Vec<V>| {
        stack
            .pop()
            .ok_or_else(|| "pickle stack underflow".to_string())
    };
    let pop_mark = |stack: &mut Vec<V>| -> Result<Vec<V>, Error> {
        let at = stack
            .iter()
            .rposition(|v| matches!(v, V::Mark))
            .ok_or("pickle mark missing")?;
        let items = stack.split_off(at + 1);
        stack.pop();
        Ok(items)
    };
    loop {
        let op = *take(&mut i, 1)?.first().expect("one byte");
        match op {
            0x80 => {
                take(&mut i, 1)?;
            }
            0x95 => {
                take(&mut i, 8)?;
            }
            b'}' => stack.push(V::Dict(Vec::new())),
            b']' => stack.push(V::List(Vec::new())),
            b')' => stack.push(V::Tuple(Vec::new())),
            b'(' => stack.push(V::Mark),
            b'N' => stack.push(V::None),
            0x88 => stack.push(V::Bool(true)),
            0x89 => stack.push(V::Bool(false)),
            b'K' => stack.push(V::Int(take(&mut i, 1)?[0] as i64)),
            b'M' => {
                let s = take(&mut i, 2)?;
                stack.push(V::Int(u16::from_le_bytes([s[0], s[1]]) as i64))
            }
            b'J' => {
                let s = take(&mut i, 4)?;
                stack.push(V::Int(i32::from_le_bytes([s[0], s[1], s[2], s[3]]) as i64))
            }
            0x8a => {
                let n = take(&mut i, 1)?[0] as usize;
                let s = take(&mut i, n)?;
                if n > 8 {
                    return Err("integer too large".into());
                }
                let mut buf = if s.last().is_some_and(|b| b & 0x80 != 0) {
                    [0xffu8; 8]
                } else {
                    [0u8; 8]
                };
                buf[..n].copy_from_slice(s);
                stack.push(V::Int(i64::from_le_bytes(buf)))
            }
            b'G' => {
                let s = take(&mut i, 8)?;
                stack.push(V::Float(f64::from_be_bytes(s.try_into().expect("8 bytes"))))
            }
            b'X' => {
                let s = take(&mut i, 4)?;
                let n = u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize;
                stack.push(V::Str(
                    String::from_utf8_lossy(take(&mut i, n)?).into_owned(),
                ))
            }
            0x8c | b'U' => {
                let n = take(&mut i, 1)?[0] as usize;
                stack.push(V::Str(
                    String::from_utf8_lossy(take(&mut i, n)?).into_owned(),
                ))
            }
            b'c' => {
                let rest = &code[i..];
                let mut lines = rest.splitn(3, |&b| b == b'\n');
                let module = lines.next().ok_or("truncated global")?;
                let name = lines.next().ok_or("truncated global")?;
                i += module.len() + name.len() + 2;
                stack.push(V::Global(format!(
                    "{}.{}",
                    String::from_utf8_lossy(module),
                    String::from_utf8_lossy(name)
                )))
            }
            b'q' => {
                let k = take(&mut i, 1)?[0] as u32;
                memo.insert(k, stack.last().cloned().ok_or("empty stack")?);
            }
            b'r' => {
                let s = take(&mut i, 4)?;
                let k = u32::from_le_bytes([s[0], s[1], s[2], s[3]]);
                memo.insert(k, stack.last().cloned().ok_or("empty stack")?);
            }
            0x94 => {
                let k = memo.len() as u32;
                memo.insert(k, stack.last().cloned().ok_or("empty stack")?);
            }
            b'h' => {
                let k = take(&mut i, 1)?[0] as u32;
                stack.push(memo.get(&k).cloned().ok_or("unknown memo")?)
            }
            b'j' => {
                let s = take(&mut i, 4)?;
                let k = u32::from_le_bytes([s[0], s[1], s[2], s[3]]);
                stack.push(memo.get(&k).cloned().ok_or("unknown memo")?)
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(V::Tuple(items))
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err("pickle stack underflow".into());
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(V::Tuple(items))
            }
            b'a' => {
                let v = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(V::List(l)) => l.push(v),
                    _ => return Err("APPEND to a non-list".into()),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack)?;
                match stack.last_mut() {
                    Some(V::List(l)) => l.extend(items),
                    _ => return Err("APPENDS to a non-list".into()),
                }
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop(&mut stack)?;
                    let k = pop(&mut stack)?;
                    vec![k, v]
                } else {
                    pop_mark(&mut stack)?
                };
                match stack.last_mut() {
                    Some(V::Dict(d)) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    _ => return Err("SETITEMS on a non-dict".into()),
                }
            }
            b'b' => {
                // BUILD: a state for the object below (an OrderedDict's `_metadata`): ignored.
                pop(&mut stack)?;
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                let V::Tuple(p) = pid else {
                    return Err("persistent id is not a tuple".into());
                };
                match (p.first(), p.get(1), p.get(2)) {
                    (Some(V::Str(tag)), Some(V::Global(class)), Some(V::Str(key)))
                        if tag == "storage" =>
                    {
                        stack.push(V::Storage {
                            kind: storage_kind(class)?,
                            key: key.clone(),
                        })
                    }
                    _ => return Err("unsupported persistent id".into()),
                }
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let f = pop(&mut stack)?;
                let V::Global(name) = f else {
                    return Err("REDUCE of a non-global".into());
                };
                let V::Tuple(args) = args else {
                    return Err(format!("{name}: arguments are not a tuple"));
                };
                match name.as_str() {
                    "collections.OrderedDict" => stack.push(V::Dict(Vec::new())),
                    "torch._utils._rebuild_tensor_v2" => {
                        let (
                            Some(V::Storage { kind, key }),
                            Some(V::Int(offset)),
                            Some(size),
                            Some(stride),
                        ) = (args.first(), args.get(1), args.get(2), args.get(3))
                        else {
                            return Err("_rebuild_tensor_v2: unexpected arguments".into());
                        };
                        let size = ints(size, "tensor size")?;
                        let stride = ints(stride, "tensor stride")?;
                        let flat = storage(*kind, key)?;
                        let need = size
                            .iter()
                            .zip(&stride)
                            .map(|(&n, &s)| (n - 1).max(0) * s)
                            .sum::<i64>()
                            + offset
                            + 1;
                        if size.iter().all(|&n| n > 0) && need > flat.size()[0] {
                            return Err(format!("storage {key} is too small for its tensor"));
                        }
                        let t = flat.as_strided(&size, &stride, Some(*offset)).contiguous();
                        tensors.push(t);
                        stack.push(V::Tensor(tensors.len() - 1))
                    }
                    "torch._utils._rebuild_parameter" => match args.first() {
                        Some(t @ V::Tensor(_)) => stack.push(t.clone()),
                        _ => return Err("_rebuild_parameter: unexpected arguments".into()),
                    },
                    other => {
                        return Err(format!(
                            "the pickle calls {other}, which a state dict does not (a whole \
                             pickled model instead of model.state_dict()?)"
                        ))
                    }
                }
            }
            b'.' => break,
            other => return Err(format!("unsupported pickle opcode 0x{other:02x}")),
        }
    }
    let top = stack.pop().ok_or("empty pickle")?;
    let V::Dict(items) = top else {
        return Err("the pickle is not a dict of tensors (a whole pickled model?)".into());
    };
    let mut out = Vec::new();
    for (k, v) in items {
        match (k, v) {
            (V::Str(name), V::Tensor(t)) => out.push((name, tensors[t].shallow_clone())),
            (V::Str(name), _) => return Err(format!("entry {name} is not a tensor")),
            _ => return Err("a key of the dict is not a string".into()),
        }
    }
    Ok(out)
}
