"""System files (YAML): a file with a block read, run and written to HDF5."""

import h5py
import numpy as np

from lapcam.pipeline.cosim import CosimResult, System, run


def test_yaml_system_and_hdf5(fmus, tmp_path):
    paths, _ = fmus
    text = f"""
fmus: {{plant: {paths['Plant']}}}
inputs:
  plant.H: 0.026
connections:
  - [controller.D, plant.D]
blocks:
  - type: proportional_force_controller
    name: controller
    sample_time_s: 0.01
    force_input: plant.F_c
    set_point_N: 1.5
    gain_m_per_N: 0.002
run: {{stop_time_s: 0.2}}
"""
    (tmp_path / "s.yaml").write_text(text)
    system = System.from_yaml(tmp_path / "s.yaml")
    r = run(system, system.run_settings["stop_time_s"], progress=False)
    assert isinstance(r, CosimResult)
    # the controller lowers F_c from 2.0 N towards its set point 1.5 N by raising D
    assert r["controller.D"][-1] > 0.010 and r["plant.F_c"][-1] < 1.95
    # D applied to the plant is the controller's held output
    np.testing.assert_array_equal(r["plant.D"], r["controller.D"])
    path = r.to_hdf5(tmp_path / "out" / "cosim.h5")
    with h5py.File(path) as f:
        assert list(f)[0] == "time_s"
        assert f["plant.F_c"].attrs["unit"] == "N" and f["controller.D"].attrs["unit"] == "m"
        np.testing.assert_array_equal(f["plant.F_c"][:], r["plant.F_c"])
    assert r.plot(tmp_path / "out" / "signals.png").stat().st_size > 1000
