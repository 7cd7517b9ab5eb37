//! A ROS 1 bag (format 2.0, uncompressed) holding one latched
//! `nav_msgs/OccupancyGrid` per grid, on `/semapp/<name>`: `rosbag play`
//! replays it into RViz, and `rosbags-convert` turns it into a ROS 2 bag.
//!
//! Layout (<http://wiki.ros.org/Bags/Format/2.0>): the magic line, a bag
//! header padded to 4096 bytes, one chunk (connection and message records)
//! followed by its index records, then the connection records again and
//! the chunk info record, where the bag header's `index_pos` points.

use std::path::Path;

use super::nav2::check_name;
use super::{CellValues, ExportError, Placement, Result};
use crate::io::atomic_write;

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
const OP_MESSAGE: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;
const BAG_HEADER_LEN: usize = 4096;

const OCCUPANCY_GRID: &str = "nav_msgs/OccupancyGrid";
const OCCUPANCY_GRID_MD5: &str = "3381f2d731d4076ec5c71b0759edbe4e";
const OCCUPANCY_GRID_DEFINITION: &str = "std_msgs/Header header
nav_msgs/MapMetaData info
int8[] data
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
================================================================================
MSG: nav_msgs/MapMetaData
time map_load_time
float32 resolution
uint32 width
uint32 height
geometry_msgs/Pose origin
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
";

/// A ROS time: seconds and nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stamp {
    pub sec: u32,
    pub nsec: u32,
}

impl Stamp {
    fn bytes(self) -> [u8; 8] {
        let mut b = [0; 8];
        b[..4].copy_from_slice(&self.sec.to_le_bytes());
        b[4..].copy_from_slice(&self.nsec.to_le_bytes());
        b
    }
}

/// Writes `path`: one `nav_msgs/OccupancyGrid` on `/semapp/<name>` per
/// `(name, values)`, all in `frame_id`, placed by `placement`, stamped
/// `stamp`.
pub fn write_bag(
    path: &Path,
    grids: &[(String, CellValues)],
    placement: &Placement,
    frame_id: &str,
    stamp: Stamp,
) -> Result<()> {
    if grids.is_empty() {
        return Err(ExportError::Invalid("a bag needs at least one grid".into()));
    }
    for (i, (name, _)) in grids.iter().enumerate() {
        check_name(name)?;
        if grids[..i].iter().any(|(n, _)| n == name) {
            return Err(ExportError::Invalid(format!(
                "two grids named {name:?}: topics must differ"
            )));
        }
    }
    let mut file = MAGIC.to_vec();
    let header_pos = file.len();
    file.resize(header_pos + BAG_HEADER_LEN, 0);

    // The chunk: every connection, then every message.
    let chunk_pos = file.len() as u64;
    let mut chunk = Vec::new();
    let topics: Vec<String> = grids.iter().map(|(n, _)| format!("/semapp/{n}")).collect();
    for (conn, topic) in topics.iter().enumerate() {
        connection_record(&mut chunk, conn as i32, topic);
    }
    let mut offsets = Vec::new();
    for (conn, (_, values)) in grids.iter().enumerate() {
        offsets.push(chunk.len() as u32);
        let msg = occupancy_grid(values, placement, frame_id, stamp)?;
        record(
            &mut chunk,
            &[
                ("op", vec![OP_MESSAGE]),
                ("conn", (conn as i32).to_le_bytes().to_vec()),
                ("time", stamp.bytes().to_vec()),
            ],
            &msg,
        );
    }
    let size = u32::try_from(chunk.len())
        .map_err(|_| ExportError::Invalid("grids too large for one 4 GiB chunk".into()))?;
    record(
        &mut file,
        &[
            ("op", vec![OP_CHUNK]),
            ("compression", b"none".to_vec()),
            ("size", size.to_le_bytes().to_vec()),
        ],
        &chunk,
    );
    for (conn, &offset) in offsets.iter().enumerate() {
        let mut data = stamp.bytes().to_vec();
        data.extend_from_slice(&offset.to_le_bytes());
        record(
            &mut file,
            &[
                ("op", vec![OP_INDEX]),
                ("ver", 1i32.to_le_bytes().to_vec()),
                ("conn", (conn as i32).to_le_bytes().to_vec()),
                ("count", 1i32.to_le_bytes().to_vec()),
            ],
            &data,
        );
    }

    // The index: connections again, and the chunk's summary.
    let index_pos = file.len() as u64;
    for (conn, topic) in topics.iter().enumerate() {
        connection_record(&mut file, conn as i32, topic);
    }
    let mut counts = Vec::new();
    for conn in 0..grids.len() {
        counts.extend_from_slice(&(conn as i32).to_le_bytes());
        counts.extend_from_slice(&1u32.to_le_bytes());
    }
    record(
        &mut file,
        &[
            ("op", vec![OP_CHUNK_INFO]),
            ("ver", 1i32.to_le_bytes().to_vec()),
            ("chunk_pos", chunk_pos.to_le_bytes().to_vec()),
            ("start_time", stamp.bytes().to_vec()),
            ("end_time", stamp.bytes().to_vec()),
            ("count", (grids.len() as i32).to_le_bytes().to_vec()),
        ],
        &counts,
    );

    // The bag header, padded with spaces to its fixed length.
    let mut header = Vec::new();
    let fields = header_fields(&[
        ("op", vec![OP_BAG_HEADER]),
        ("index_pos", index_pos.to_le_bytes().to_vec()),
        ("conn_count", (grids.len() as i32).to_le_bytes().to_vec()),
        ("chunk_count", 1i32.to_le_bytes().to_vec()),
    ]);
    let padding = BAG_HEADER_LEN - 8 - fields.len();
    header.extend_from_slice(&(fields.len() as u32).to_le_bytes());
    header.extend_from_slice(&fields);
    header.extend_from_slice(&(padding as u32).to_le_bytes());
    header.resize(BAG_HEADER_LEN, b' ');
    file[header_pos..header_pos + BAG_HEADER_LEN].copy_from_slice(&header);
    atomic_write(path, &file)?;
    Ok(())
}

fn header_fields(fields: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (name, value) in fields {
        out.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
        out.extend_from_slice(name.as_bytes());
        out.push(b'=');
        out.extend_from_slice(value);
    }
    out
}

fn record(out: &mut Vec<u8>, fields: &[(&str, Vec<u8>)], data: &[u8]) {
    let header = header_fields(fields);
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
}

fn connection_record(out: &mut Vec<u8>, conn: i32, topic: &str) {
    let data = header_fields(&[
        ("topic", topic.as_bytes().to_vec()),
        ("type", OCCUPANCY_GRID.as_bytes().to_vec()),
        ("md5sum", OCCUPANCY_GRID_MD5.as_bytes().to_vec()),
        (
            "message_definition",
            OCCUPANCY_GRID_DEFINITION.as_bytes().to_vec(),
        ),
        ("callerid", b"/semapp".to_vec()),
        // A map is published once: late subscribers (RViz) still get it.
        ("latching", b"1".to_vec()),
    ]);
    record(
        out,
        &[
            ("op", vec![OP_CONNECTION]),
            ("conn", conn.to_le_bytes().to_vec()),
            ("topic", topic.as_bytes().to_vec()),
        ],
        &data,
    );
}

/// A `nav_msgs/OccupancyGrid` in ROS 1's serialisation (little endian).
fn occupancy_grid(
    values: &CellValues,
    placement: &Placement,
    frame_id: &str,
    stamp: Stamp,
) -> Result<Vec<u8>> {
    let dim = |n: usize| {
        u32::try_from(n).map_err(|_| ExportError::Invalid(format!("{n} cells on a side")))
    };
    let mut m = Vec::with_capacity(values.values.len() + 128);
    m.extend_from_slice(&0u32.to_le_bytes()); // header.seq
    m.extend_from_slice(&stamp.bytes());
    m.extend_from_slice(&dim(frame_id.len())?.to_le_bytes());
    m.extend_from_slice(frame_id.as_bytes());
    m.extend_from_slice(&stamp.bytes()); // info.map_load_time
    m.extend_from_slice(&(placement.resolution as f32).to_le_bytes());
    m.extend_from_slice(&dim(values.width)?.to_le_bytes());
    m.extend_from_slice(&dim(values.height)?.to_le_bytes());
    let [x, y, yaw] = placement.origin;
    let (qz, qw) = ((yaw / 2.0).sin(), (yaw / 2.0).cos());
    for v in [x, y, 0.0, 0.0, 0.0, qz, qw] {
        m.extend_from_slice(&v.to_le_bytes());
    }
    let data = values.bottom_up();
    m.extend_from_slice(&dim(data.len())?.to_le_bytes());
    m.extend_from_slice(&data);
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bag_header_is_padded_and_points_at_the_index() {
        let values = CellValues {
            width: 3,
            height: 2,
            values: vec![0, 1, 2, 3, 4, 5],
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bag");
        let placement = Placement::new(0.5, [1.0, 2.0, 0.0]).unwrap();
        write_bag(
            &path,
            &[("occupancy".into(), values)],
            &placement,
            "map",
            Stamp::default(),
        )
        .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(MAGIC));
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().unwrap()) as usize;
        let h = MAGIC.len();
        let (hlen, dlen) = (u32_at(h), u32_at(h + 4 + u32_at(h)));
        assert_eq!(8 + hlen + dlen, BAG_HEADER_LEN);
        // index_pos is the position of a connection record (op 0x07).
        let fields = &bytes[h + 4..h + 4 + hlen];
        let at = fields.windows(10).position(|w| w == b"index_pos=").unwrap() + 10;
        let index_pos = u64::from_le_bytes(fields[at..at + 8].try_into().unwrap()) as usize;
        let first = &bytes[index_pos + 4..index_pos + 4 + u32_at(index_pos)];
        assert!(first
            .windows(4)
            .any(|w| w == [b'o', b'p', b'=', OP_CONNECTION]));
    }

    #[test]
    fn duplicate_or_bad_topic_names_are_refused() {
        let v = CellValues {
            width: 1,
            height: 1,
            values: vec![0],
        };
        let p = Placement::new(1.0, [0.0; 3]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.bag");
        let twice = [("a".to_string(), v.clone()), ("a".to_string(), v.clone())];
        assert!(write_bag(&path, &twice, &p, "map", Stamp::default()).is_err());
        let bad = [("a b".to_string(), v)];
        assert!(write_bag(&path, &bad, &p, "map", Stamp::default()).is_err());
        assert!(write_bag(&path, &[], &p, "map", Stamp::default()).is_err());
        assert!(!path.exists());
    }
}
