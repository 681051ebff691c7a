"""Exporters: dense-map point clouds (binary PLY / PCD), results-folder re-export, the HTML report.

`write_report_html` is imported on first use (it pulls in OpenCV).
"""
from .pcd import PcdWriter, read_pcd, write_pcd
from .ply import PlyWriter, PointCloud, iter_ply, read_ply, write_ply
from .results import export_results


def __getattr__(name):
    if name == "write_report_html":
        from .report_html import write_report_html  # noqa: PLC0415

        return write_report_html
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["PlyWriter", "PcdWriter", "PointCloud", "read_ply", "iter_ply", "write_ply", "read_pcd", "write_pcd",
           "export_results", "write_report_html"]
