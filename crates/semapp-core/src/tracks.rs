//! Trajectory formats: SDD `annotations.txt`, a plain CSV, and SDD's scale table.
//!
//! Positions are in metres in the map frame: origin at the top-left corner of
//! the image, x to the right, y downwards (image convention), so a position
//! divided by the cell size is a (col, row) cell coordinate.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TracksError {
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("{path}:{line}: {message}")]
    Syntax {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: no entry for scene \"{scene}\" video \"{video}\"")]
    NoScale {
        path: PathBuf,
        scene: String,
        video: String,
    },
}

type Result<T> = std::result::Result<T, TracksError>;

/// One position of one agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Seconds from the start of the recording.
    pub t: f64,
    /// Metres from the left edge of the map.
    pub x: f64,
    /// Metres from the top edge of the map.
    pub y: f64,
}

/// The time-ordered samples of one agent.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub id: u64,
    pub label: String,
    pub samples: Vec<Sample>,
}

/// All tracks of one recording.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrackSet {
    pub tracks: Vec<Track>,
}

impl TrackSet {
    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }

    pub fn sample_count(&self) -> usize {
        self.tracks.iter().map(|t| t.samples.len()).sum()
    }

    /// Groups unordered `(id, label, sample)` rows into tracks sorted by id,
    /// each track sorted by time.
    pub fn from_rows(rows: HashMap<u64, Track>) -> Self {
        let mut tracks: Vec<Track> = rows.into_values().collect();
        tracks.sort_by_key(|t| t.id);
        for t in &mut tracks {
            t.samples.sort_by(|a, b| a.t.total_cmp(&b.t));
        }
        Self { tracks }
    }
}

/// Which SDD annotation rows to keep and how to convert them.
#[derive(Debug, Clone, PartialEq)]
pub struct SddOptions {
    /// Labels to keep (case-insensitive); empty keeps every agent type.
    pub labels: Vec<String>,
    /// Metres per image pixel of the video (`estimated_scales.yaml`).
    pub metres_per_pixel: f64,
    /// Frame rate of the annotations (SDD: 30 fps).
    pub fps: f64,
    /// Keep rows flagged `lost` (outside the view, box frozen); off by default.
    pub keep_lost: bool,
}

impl SddOptions {
    /// Pedestrians only, 30 fps, lost rows dropped.
    pub fn pedestrians(metres_per_pixel: f64) -> Self {
        Self {
            labels: vec!["Pedestrian".into()],
            metres_per_pixel,
            fps: 30.0,
            keep_lost: false,
        }
    }
}

/// A trajectory file's layout.
#[derive(Debug, Clone, PartialEq)]
pub enum TrackFormat {
    /// SDD `annotations.txt`, pixels converted by the options.
    Sdd(SddOptions),
    /// The plain CSV `track_id,t_s,x_m,y_m` of [`read_track_csv`].
    Csv,
}

/// How [`stream_tracks`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Streamed {
    /// Every track was handed over, this many of them.
    Tracks(usize),
    /// The track on this line had already been handed over: the file's rows
    /// are not grouped by track, and nothing handed over so far is complete.
    Ungrouped { line: usize },
}

/// Reads an SDD `annotations.txt`: space-separated
/// `track xmin ymin xmax ymax frame lost occluded generated "label"`, one row
/// per track per frame. Keeps the box centre of rows whose label is selected.
pub fn read_sdd_annotations(path: &Path, opts: &SddOptions) -> Result<TrackSet> {
    read_tracks(path, &TrackFormat::Sdd(opts.clone()))
}

/// Reads a plain trajectory CSV `track_id,t_s,x_m,y_m` (header optional;
/// `#` comments and blank lines ignored). All tracks get the label "Pedestrian".
pub fn read_track_csv(path: &Path) -> Result<TrackSet> {
    read_tracks(path, &TrackFormat::Csv)
}

/// Reads a whole trajectory file, its rows in any order: tracks sorted by
/// id, each sorted by time.
pub fn read_tracks(path: &Path, format: &TrackFormat) -> Result<TrackSet> {
    let mut rows: HashMap<u64, Track> = HashMap::new();
    // The track of the last row stays out of the map: rows of one track
    // usually follow each other, so most rows need no lookup.
    let mut current: Option<Track> = None;
    for_each_row(path, format, |id, label, sample, _| match &mut current {
        Some(t) if t.id == id => t.samples.push(sample),
        _ => {
            let mut t = rows.remove(&id).unwrap_or_else(|| new_track(id, label));
            t.samples.push(sample);
            if let Some(done) = current.replace(t) {
                rows.insert(done.id, done);
            }
        }
    })?;
    if let Some(done) = current {
        rows.insert(done.id, done);
    }
    Ok(TrackSet::from_rows(rows))
}

/// Streams a trajectory file whose rows are grouped by track (each track's
/// rows contiguous, as in SDD's files and [`write_track_csv`]'s): `each`
/// gets every track, sorted by time, as soon as its last row is read, so
/// memory holds one track however long the file. A track that reappears
/// after its group ended stops the stream with [`Streamed::Ungrouped`]:
/// the caller then starts again from [`read_tracks`].
pub fn stream_tracks(
    path: &Path,
    format: &TrackFormat,
    mut each: impl FnMut(Track),
) -> Result<Streamed> {
    let mut finished: std::collections::HashSet<u64> = std::collections::HashSet::new();
    let mut current: Option<Track> = None;
    let mut handed = 0usize;
    let ungrouped = std::cell::Cell::new(None);
    let mut finish = |mut track: Track| {
        track.samples.sort_by(|a, b| a.t.total_cmp(&b.t));
        handed += 1;
        each(track);
    };
    let mut rows = |id: u64, label: &[u8], sample: Sample, line: usize| match &mut current {
        Some(t) if t.id == id => t.samples.push(sample),
        _ if finished.contains(&id) => ungrouped.set(Some(line)),
        _ => {
            let mut next = new_track(id, label);
            next.samples.push(sample);
            if let Some(done) = current.replace(next) {
                finished.insert(done.id);
                finish(done);
            }
        }
    };
    for_each_row_until(path, format, &mut rows, || ungrouped.get().is_some())?;
    if let Some(line) = ungrouped.get() {
        return Ok(Streamed::Ungrouped { line });
    }
    if let Some(done) = current.take() {
        finish(done);
    }
    Ok(Streamed::Tracks(handed))
}

fn new_track(id: u64, label: &[u8]) -> Track {
    Track {
        id,
        label: String::from_utf8_lossy(label).into_owned(),
        samples: Vec::new(),
    }
}

fn for_each_row(
    path: &Path,
    format: &TrackFormat,
    mut row: impl FnMut(u64, &[u8], Sample, usize),
) -> Result<()> {
    for_each_row_until(path, format, &mut row, || false)
}

/// Calls `row(id, label, sample, line)` for every kept row of the file, one
/// line in memory at a time, until `stop()` says so; errors name file and line.
fn for_each_row_until(
    path: &Path,
    format: &TrackFormat,
    row: &mut impl FnMut(u64, &[u8], Sample, usize),
    mut stop: impl FnMut() -> bool,
) -> Result<()> {
    let file = File::open(path).map_err(crate::io::at(path))?;
    let mut reader = BufReader::with_capacity(1 << 16, file);
    let wanted: Vec<Vec<u8>> = match format {
        TrackFormat::Sdd(opts) => opts
            .labels
            .iter()
            .map(|l| l.to_ascii_lowercase().into_bytes())
            .collect(),
        TrackFormat::Csv => Vec::new(),
    };
    let mut buf = Vec::with_capacity(128);
    let mut line_no = 0usize;
    while !stop() {
        buf.clear();
        let n = reader
            .read_until(b'\n', &mut buf)
            .map_err(crate::io::at(path))?;
        if n == 0 {
            break;
        }
        line_no += 1;
        let line = trim_ascii(&buf);
        let syntax = |message: String| TracksError::Syntax {
            path: path.to_owned(),
            line: line_no,
            message,
        };
        match format {
            TrackFormat::Sdd(opts) => {
                if line.is_empty() {
                    continue;
                }
                let r = parse_sdd_row(line).map_err(syntax)?;
                if r.lost && !opts.keep_lost {
                    continue;
                }
                if !wanted.is_empty() && !wanted.iter().any(|w| r.label.eq_ignore_ascii_case(w)) {
                    continue;
                }
                let cx = 0.5 * (r.xmin + r.xmax) as f64;
                let cy = 0.5 * (r.ymin + r.ymax) as f64;
                let sample = Sample {
                    t: r.frame as f64 / opts.fps,
                    x: cx * opts.metres_per_pixel,
                    y: cy * opts.metres_per_pixel,
                };
                row(r.track, r.label, sample, line_no);
            }
            TrackFormat::Csv => {
                if line.is_empty() || line.starts_with(b"#") {
                    continue;
                }
                match parse_csv_row(line, line_no == 1).map_err(syntax)? {
                    Some((id, sample)) => row(id, b"Pedestrian", sample, line_no),
                    None => continue, // header
                }
            }
        }
    }
    Ok(())
}

/// One `track_id,t_s,x_m,y_m` row; `None` for a header on the first line.
fn parse_csv_row(line: &[u8], first: bool) -> std::result::Result<Option<(u64, Sample)>, String> {
    let line = std::str::from_utf8(line).map_err(|_| "not UTF-8 text".to_string())?;
    let fields: Vec<&str> = line.split(',').map(str::trim).collect();
    if fields.len() != 4 {
        return Err(format!(
            "expected 4 fields track_id,t_s,x_m,y_m, got {}",
            fields.len()
        ));
    }
    if first && fields[0].parse::<u64>().is_err() {
        return Ok(None);
    }
    let id: u64 = fields[0]
        .parse()
        .map_err(|_| format!("track_id \"{}\" is not an integer", fields[0]))?;
    let num = |k: usize, name: &str| -> std::result::Result<f64, String> {
        let v: f64 = fields[k]
            .parse()
            .map_err(|_| format!("{name} \"{}\" is not a number", fields[k]))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{name} is not finite"))
        }
    };
    Ok(Some((
        id,
        Sample {
            t: num(1, "t_s")?,
            x: num(2, "x_m")?,
            y: num(3, "y_m")?,
        },
    )))
}

struct SddRow<'a> {
    track: u64,
    xmin: i64,
    ymin: i64,
    xmax: i64,
    ymax: i64,
    frame: u64,
    lost: bool,
    label: &'a [u8],
}

fn trim_ascii(b: &[u8]) -> &[u8] {
    let start = b
        .iter()
        .position(|c| !c.is_ascii_whitespace())
        .unwrap_or(b.len());
    let end = b
        .iter()
        .rposition(|c| !c.is_ascii_whitespace())
        .map_or(start, |e| e + 1);
    &b[start..end]
}

#[inline]
fn parse_int(field: &[u8], what: &str) -> std::result::Result<i64, String> {
    let (neg, digits) = match field.first() {
        Some(b'-') => (true, &field[1..]),
        _ => (false, field),
    };
    if digits.is_empty() || digits.len() > 18 {
        return Err(format!(
            "{what} \"{}\" is not an integer",
            String::from_utf8_lossy(field)
        ));
    }
    let mut v: i64 = 0;
    for &c in digits {
        if !c.is_ascii_digit() {
            return Err(format!(
                "{what} \"{}\" is not an integer",
                String::from_utf8_lossy(field)
            ));
        }
        v = v * 10 + (c - b'0') as i64;
    }
    Ok(if neg { -v } else { v })
}

#[inline]
fn parse_sdd_row(line: &[u8]) -> std::result::Result<SddRow<'_>, String> {
    let mut it = line
        .split(|c| *c == b' ' || *c == b'\t')
        .filter(|f| !f.is_empty());
    const NAMES: [&str; 9] = [
        "track id",
        "xmin",
        "ymin",
        "xmax",
        "ymax",
        "frame",
        "lost",
        "occluded",
        "generated",
    ];
    let mut v = [0i64; 9];
    for (k, name) in NAMES.iter().enumerate() {
        let f = it.next().ok_or_else(|| {
            format!("expected 10 fields (track xmin ymin xmax ymax frame lost occluded generated \"label\"), missing {name}")
        })?;
        v[k] = parse_int(f, name)?;
    }
    // The label is quoted and may in principle contain spaces: take the rest.
    let rest_start = it.next().ok_or("missing label (10th field)")?;
    let offset = rest_start.as_ptr() as usize - line.as_ptr() as usize;
    let raw = trim_ascii(&line[offset..]);
    let label = raw
        .strip_prefix(b"\"")
        .and_then(|r| r.strip_suffix(b"\""))
        .unwrap_or(raw);
    if v[0] < 0 || v[5] < 0 {
        return Err("track id and frame must be non-negative".into());
    }
    for (k, name) in [(6, "lost"), (7, "occluded"), (8, "generated")] {
        if v[k] != 0 && v[k] != 1 {
            return Err(format!("{name} flag must be 0 or 1, got {}", v[k]));
        }
    }
    Ok(SddRow {
        track: v[0] as u64,
        xmin: v[1],
        ymin: v[2],
        xmax: v[3],
        ymax: v[4],
        frame: v[5] as u64,
        lost: v[6] == 1,
        label,
    })
}

/// Writes tracks as the plain CSV that [`read_track_csv`] reads.
pub fn write_track_csv(tracks: &TrackSet, out: &mut impl std::io::Write) -> std::io::Result<()> {
    writeln!(out, "track_id,t_s,x_m,y_m")?;
    for t in &tracks.tracks {
        for s in &t.samples {
            writeln!(out, "{},{},{},{}", t.id, s.t, s.x, s.y)?;
        }
    }
    Ok(())
}

/// SDD's `estimated_scales.yaml`: metres per pixel of each scene's videos.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SddScales {
    path: PathBuf,
    scales: HashMap<(String, String), f64>,
}

impl SddScales {
    /// Reads the two-level `scene: videoN: scale: x` layout of the file. A
    /// full YAML parser is not needed for this fixed shape; anything else is
    /// reported with its line.
    pub fn read(path: &Path) -> Result<Self> {
        let text = crate::io::read_to_string(path)?;
        let mut scales = HashMap::new();
        let mut scene: Option<String> = None;
        let mut video: Option<String> = None;
        for (i, raw) in text.lines().enumerate() {
            let no_comment = raw.split('#').next().unwrap_or("");
            if no_comment.trim().is_empty() {
                continue;
            }
            let indent = no_comment.len() - no_comment.trim_start().len();
            let syntax = |message: String| TracksError::Syntax {
                path: path.to_owned(),
                line: i + 1,
                message,
            };
            let (key, value) = no_comment
                .trim()
                .split_once(':')
                .ok_or_else(|| syntax("expected \"key:\" or \"key: value\"".into()))?;
            let (key, value) = (key.trim(), value.trim());
            match (indent, value.is_empty()) {
                (0, true) => {
                    scene = Some(key.to_owned());
                    video = None;
                }
                (_, true) if scene.is_some() => video = Some(key.to_owned()),
                (_, false) if key == "scale" => {
                    let (Some(s), Some(v)) = (&scene, &video) else {
                        return Err(syntax("scale outside a scene/video block".into()));
                    };
                    let x: f64 = value
                        .parse()
                        .map_err(|_| syntax(format!("scale \"{value}\" is not a number")))?;
                    if !(x > 0.0 && x.is_finite()) {
                        return Err(syntax(format!("scale {x} must be positive")));
                    }
                    scales.insert((s.clone(), v.clone()), x);
                }
                (_, false) => {} // certainty and other per-video fields
                _ => return Err(syntax(format!("unexpected key \"{key}\""))),
            }
        }
        Ok(Self {
            path: path.to_owned(),
            scales,
        })
    }

    /// Metres per pixel of `scene`/`video` (e.g. "gates", "video2").
    pub fn get(&self, scene: &str, video: &str) -> Result<f64> {
        self.scales
            .get(&(scene.to_owned(), video.to_owned()))
            .copied()
            .ok_or_else(|| TracksError::NoScale {
                path: self.path.clone(),
                scene: scene.into(),
                video: video.into(),
            })
    }

    pub fn len(&self) -> usize {
        self.scales.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scales.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn write_tmp(text: &str) -> tempfile::NamedTempFile {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        f.write_all(text.as_bytes()).unwrap();
        f
    }

    #[test]
    fn sdd_rows_filter_labels_drop_lost_and_use_box_centres() {
        let f = write_tmp(
            "0 10 20 30 40 60 0 0 0 \"Pedestrian\"\n\
             0 12 20 32 40 30 0 1 1 \"Pedestrian\"\n\
             0 14 20 34 40 90 1 0 0 \"Pedestrian\"\n\
             1 0 0 10 10 0 0 0 0 \"Biker\"\n",
        );
        let ts = read_sdd_annotations(f.path(), &SddOptions::pedestrians(0.5)).unwrap();
        assert_eq!(ts.len(), 1);
        let s = &ts.tracks[0].samples;
        assert_eq!(s.len(), 2); // the lost row is gone
                                // Sorted by time: frame 30 first, centre (22, 30) px -> (11, 15) m.
        assert_eq!(
            s[0],
            Sample {
                t: 1.0,
                x: 11.0,
                y: 15.0
            }
        );
        assert_eq!(
            s[1],
            Sample {
                t: 2.0,
                x: 10.0,
                y: 15.0
            }
        );
        let all = SddOptions {
            labels: vec![],
            ..SddOptions::pedestrians(1.0)
        };
        assert_eq!(read_sdd_annotations(f.path(), &all).unwrap().len(), 2);
    }

    #[test]
    fn sdd_errors_name_file_and_line() {
        let f = write_tmp("0 1 2 3 4 5 0 0 0 \"Pedestrian\"\n0 1 2 x 4 5 0 0 0 \"Pedestrian\"\n");
        let err = read_sdd_annotations(f.path(), &SddOptions::pedestrians(1.0)).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains(":2: xmax \"x\" is not an integer"), "{msg}");
        let f = write_tmp("0 1 2 3 4 5 0 0\n");
        let msg = read_sdd_annotations(f.path(), &SddOptions::pedestrians(1.0))
            .unwrap_err()
            .to_string();
        assert!(msg.contains(":1: expected 10 fields"), "{msg}");
    }

    #[test]
    fn csv_round_trip() {
        let f = write_tmp("track_id,t_s,x_m,y_m\n2,0.5,1.0,2.0\n1,0,3,4\n2,0.0,1.5,2.5\n");
        let ts = read_track_csv(f.path()).unwrap();
        assert_eq!(ts.len(), 2);
        assert_eq!(
            ts.tracks[1].samples[0],
            Sample {
                t: 0.0,
                x: 1.5,
                y: 2.5
            }
        );
        let mut out = Vec::new();
        write_track_csv(&ts, &mut out).unwrap();
        let g = write_tmp(std::str::from_utf8(&out).unwrap());
        assert_eq!(read_track_csv(g.path()).unwrap(), ts);
        let bad = write_tmp("1,0,nan-ish,4\n");
        let msg = read_track_csv(bad.path()).unwrap_err().to_string();
        assert!(msg.contains(":1: x_m"), "{msg}");
    }

    #[test]
    fn streaming_hands_over_the_tracks_the_whole_read_gives() {
        // Grouped by track, frames out of order inside a track, a biker between.
        let f = write_tmp(
            "3 0 0 2 2 30 0 0 0 \"Pedestrian\"\n\
             3 2 0 4 2 0 0 0 0 \"Pedestrian\"\n\
             7 0 0 2 2 0 0 0 0 \"Biker\"\n\
             1 4 4 6 6 60 0 0 0 \"Pedestrian\"\n\
             1 4 6 6 8 90 0 0 0 \"Pedestrian\"\n",
        );
        let format = TrackFormat::Sdd(SddOptions::pedestrians(0.5));
        let mut streamed = Vec::new();
        let end = stream_tracks(f.path(), &format, |t| streamed.push(t)).unwrap();
        assert_eq!(end, Streamed::Tracks(2));
        // File order (3 then 1), each sorted by time; the whole read sorts by id.
        assert_eq!(streamed.iter().map(|t| t.id).collect::<Vec<_>>(), [3, 1]);
        assert_eq!(streamed[0].samples[0].t, 0.0);
        let mut whole = read_tracks(f.path(), &format).unwrap().tracks;
        whole.reverse();
        assert_eq!(streamed, whole);
    }

    #[test]
    fn streaming_stops_at_a_track_that_comes_back() {
        let f = write_tmp("track_id,t_s,x_m,y_m\n1,0,0,0\n2,0,1,1\n\n1,1,0,1\n2,1,1,2\n");
        let mut handed = 0;
        let end = stream_tracks(f.path(), &TrackFormat::Csv, |_| handed += 1).unwrap();
        assert_eq!(end, Streamed::Ungrouped { line: 5 });
        assert_eq!(handed, 1);
        // The whole read takes rows in any order.
        let ts = read_track_csv(f.path()).unwrap();
        assert_eq!(ts.len(), 2);
        assert_eq!(ts.sample_count(), 4);
        // Errors still name the line, streamed or not.
        let bad = write_tmp("1,0,0,0\n1,1,x,0\n");
        let msg = stream_tracks(bad.path(), &TrackFormat::Csv, |_| {})
            .unwrap_err()
            .to_string();
        assert!(msg.contains(":2: x_m \"x\" is not a number"), "{msg}");
    }

    #[test]
    fn scales_yaml_two_level_layout() {
        let f = write_tmp(
            "bookstore:\n   video0:\n      scale: 0.0384\n      certainty: 1.0\n\ngates:\n   video2:\n      scale: 0.0373\n",
        );
        let s = SddScales::read(f.path()).unwrap();
        assert_eq!(s.get("gates", "video2").unwrap(), 0.0373);
        assert!(s.get("gates", "video9").is_err());
        let bad = write_tmp("gates:\n   video2:\n      scale: abc\n");
        assert!(SddScales::read(bad.path())
            .unwrap_err()
            .to_string()
            .contains(":3:"));
    }
}
