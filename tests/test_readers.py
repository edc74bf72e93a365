"""The dataset registry's readers: lookup, format detection, option checks, picklability."""

from __future__ import annotations

import pickle

import pytest

from logosp.data import detect_format, get_reader
from logosp.data.readers import reader_options
from logosp.data.registry import Reader, dataset_names, get_dataset
from logosp.exceptions import ConfigError, InputError


def test_every_dataset_declares_readers_with_the_interface():
    assert dataset_names() == ["demo", "nuscenes", "s3dis", "scannet", "scans",
                               "semantickitti"]
    for name in dataset_names():
        ds = get_dataset(name)
        assert ds.formats and ds.splits[0] in next(iter(ds.formats.values())).splits
        for fmt, cls in ds.formats.items():
            assert cls.dataset == name and cls.format == fmt
            # The Protocol is structural: a class missing a method is not a Reader.
            for attr in ("scene_ids", "read", "options", "has_frames", "splits"):
                assert hasattr(cls, attr), (cls, attr)
        assert (ds.classes is None) == (name == "scans")
    assert isinstance(get_reader("demo", None, n_scenes=2), Reader)
    assert not isinstance(object(), Reader)


def test_detect_real_sample_formats(shared_data):
    assert detect_format("scannet", shared_data / "scannet") == "toolkit"
    assert detect_format("nuscenes", shared_data / "nuscenes_demo") == "info"
    assert detect_format("semantickitti", shared_data / "semantickitti") == "npy"
    r = get_reader("scannet", shared_data / "scannet", frame_stride=2)
    assert r.format == "toolkit" and r.frame_stride == 2
    r2 = pickle.loads(pickle.dumps(r))
    assert r2.read("scene0000_00").n_points == 81369


def test_real_samples_read_with_class_names(shared_data):
    for dataset, root, n_classes in (("scannet", "scannet", 20), ("nuscenes", "nuscenes_demo", 16),
                                     ("semantickitti", "semantickitti", 19)):
        r = get_reader(dataset, shared_data / root)
        s = r.read(r.scene_ids()[0])
        assert s.num_classes == n_classes and len(s.class_names) == n_classes


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="unknown dataset 'kitti360'"):
        get_reader("kitti360", tmp_path)
    with pytest.raises(ConfigError, match=r"s3dis has no 'npy' reader; expected one of \['raw'\]"):
        get_reader("s3dis", tmp_path, "npy")
    with pytest.raises(InputError, match="no scannet data found"):
        detect_format("scannet", tmp_path)
    (tmp_path / "sequences").mkdir()
    with pytest.raises(ConfigError, match=r"\['frame_stride'\] do not apply .* accepts "
                                          r"\['max_distance', 'load_frames', 'image_size'\]"):
        get_reader("semantickitti", tmp_path, "raw", frame_stride=3)
    assert "frame_stride" in reader_options("scannet", "raw")
