//! SVG plots of the reports (plotters' SVG backend): curves with a seed-spread band, and
//! scatter plots with labelled points.

use std::path::Path;

use plotters::coord::combinators::LogCoord;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

/// One curve: points `(x, mean, low, high)`; the band spans `low..high`.
#[derive(Debug, Clone)]
pub struct Curve {
    /// Legend label.
    pub label: String,
    /// Points in increasing `x`.
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// One scatter series: points `(x, y, label)`.
#[derive(Debug, Clone)]
pub struct Scatter {
    /// Legend label.
    pub label: String,
    /// Points; the label is drawn next to each (empty for none).
    pub points: Vec<(f64, f64, String)>,
}

/// Axes of a plot.
#[derive(Debug, Clone)]
pub struct Axes<'a> {
    /// Title.
    pub title: &'a str,
    /// x-axis label.
    pub x: &'a str,
    /// y-axis label.
    pub y: &'a str,
    /// Logarithmic x axis.
    pub log_x: bool,
}

const SIZE: (u32, u32) = (820, 500);

fn color(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(0x1f, 0x77, 0xb4),
        RGBColor(0xd6, 0x27, 0x28),
        RGBColor(0x2c, 0xa0, 0x2c),
        RGBColor(0x94, 0x67, 0xbd),
        RGBColor(0x8c, 0x56, 0x4b),
        RGBColor(0xe3, 0x77, 0xc2),
        RGBColor(0x7f, 0x7f, 0x7f),
        RGBColor(0xff, 0x7f, 0x0e),
    ];
    C[i % C.len()]
}

fn bounds(it: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = it
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo).abs() * 0.06).max(1e-6);
    (lo - pad, hi + pad)
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("plot: {e}")
}

/// Curves with bands, one color each, into an SVG file.
pub fn curves(path: &Path, axes: &Axes<'_>, curves: &[Curve]) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (x0, x1) = bounds(curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)));
    let (y0, y1) = bounds(
        curves
            .iter()
            .flat_map(|c| c.points.iter().flat_map(|p| [p.2, p.3])),
    );
    if axes.log_x {
        let (lo, hi) = (x0.max(1e-9), x1.max(x0.max(1e-9) * 1.01));
        let x: LogCoord<f64> = (lo..hi).log_scale().into();
        let chart = chart(&root, axes, x, (y0..y1).into())?;
        draw_curves(chart, curves)?;
    } else {
        let chart = chart(&root, axes, RangedCoordf64::from(x0..x1), (y0..y1).into())?;
        draw_curves(chart, curves)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Scatter series, one color each, with point labels, into an SVG file.
pub fn scatter(path: &Path, axes: &Axes<'_>, series: &[Scatter]) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (x0, x1) = bounds(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    let (y0, y1) = bounds(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    let mut chart = chart(&root, axes, RangedCoordf64::from(x0..x1), (y0..y1).into())?;
    for (i, s) in series.iter().enumerate() {
        let c = color(i);
        chart
            .draw_series(
                s.points
                    .iter()
                    .map(|(x, y, _)| Circle::new((*x, *y), 5, c.filled())),
            )
            .map_err(err)?
            .label(s.label.clone())
            .legend(move |(x, y)| Circle::new((x + 10, y), 5, c.filled()));
        chart
            .draw_series(
                s.points
                    .iter()
                    .filter(|p| !p.2.is_empty())
                    .map(|(x, y, l)| {
                        Text::new(
                            l.clone(),
                            (*x, *y),
                            ("sans-serif", 12).into_font().color(&c),
                        )
                    }),
            )
            .map_err(err)?;
    }
    legend(&mut chart)?;
    root.present().map_err(err)?;
    Ok(())
}

type Chart<'a, 'b, X, Y> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<X, Y>>;

fn chart<'a, 'b, X>(
    root: &'a DrawingArea<SVGBackend<'b>, Shift>,
    axes: &Axes<'_>,
    x: X,
    y: RangedCoordf64,
) -> anyhow::Result<Chart<'a, 'b, X, RangedCoordf64>>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut chart = ChartBuilder::on(root)
        .caption(axes.title, ("sans-serif", 20))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(x, y)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(axes.x)
        .y_desc(axes.y)
        .draw()
        .map_err(err)?;
    Ok(chart)
}

fn draw_curves<'a, 'b: 'a, X, Y>(
    mut chart: Chart<'a, 'b, X, Y>,
    curves: &[Curve],
) -> anyhow::Result<()>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    for (i, c) in curves.iter().enumerate() {
        let col = color(i);
        if c.points.len() > 1 {
            let band: Vec<(f64, f64)> = c
                .points
                .iter()
                .map(|p| (p.0, p.3))
                .chain(c.points.iter().rev().map(|p| (p.0, p.2)))
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(band, col.mix(0.15).filled())))
                .map_err(err)?;
        }
        chart
            .draw_series(LineSeries::new(
                c.points.iter().map(|p| (p.0, p.1)),
                col.stroke_width(2),
            ))
            .map_err(err)?
            .label(c.label.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        chart
            .draw_series(
                c.points
                    .iter()
                    .map(|p| Circle::new((p.0, p.1), 3, col.filled())),
            )
            .map_err(err)?;
    }
    legend(&mut chart)
}

fn legend<'a, 'b: 'a, X, Y>(chart: &mut Chart<'a, 'b, X, Y>) -> anyhow::Result<()>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_svg_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.svg");
        let axes = Axes {
            title: "t",
            x: "budget",
            y: "return",
            log_x: true,
        };
        let c = Curve {
            label: "icem".into(),
            points: vec![(50.0, -3.0, -4.0, -2.0), (400.0, -1.0, -1.5, -0.5)],
        };
        curves(&p, &axes, &[c]).unwrap();
        let svg = std::fs::read_to_string(&p).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("icem") && svg.contains("polygon"));
        let q = dir.path().join("s.svg");
        let s = Scatter {
            label: "penalty".into(),
            points: vec![(1.0, 2.0, "w=1".into()), (2.0, 1.0, String::new())],
        };
        scatter(
            &q,
            &Axes {
                log_x: false,
                ..axes
            },
            &[s],
        )
        .unwrap();
        assert!(std::fs::read_to_string(&q).unwrap().contains("w=1"));
    }
}
