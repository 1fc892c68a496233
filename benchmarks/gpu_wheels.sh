#!/usr/bin/env bash
# Fetch, on a machine with the package registries, the wheels that benchmarks/gpu_check.py needs on a GPU machine
# whose image has CUDA PyTorch, numpy, scipy, pandas, matplotlib, pytest, lxml, absl-py and cloudpickle but not the
# rest of sb3-mib's dependencies (Python 3.12, x86-64; see benchmarks/gpu_check.py). They land in .whl/ (git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
for platform_tag in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64 any; do
  platforms+=(--platform "$platform_tag")
done
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp "${platforms[@]}" -d .whl \
  stable-baselines3==2.9.2 gymnasium==1.4.0 farama-notifications==0.0.4 mujoco==4.1.0 dm-control==1.0.53 dm-env==2.0 \
  dm-tree==0.1.10 labmaze==1.0.6 shimmy==2.1.0 glfw==2.11.1 pyopengl==4.0.0 mujoco-core==4.1.0
# The device's working tree travels in 64 MiB: drop dm_control's assets that no sb3-mib task loads (fruit fly, dog,
# soccer, test models; the ant, the corridors and the suite's walker and cheetah stay). Installed with --no-deps,
# mujoco needs no mujoco-studio (its viewer).
python3 - <<'PY'
import glob, os, zipfile
unused = ("walkers/assets/build_fruitfly/", "walkers/assets/fruitfly_v2/", "walkers/assets/dog_v2/", "soccer/assets/",
          "mujoco/testing/assets/", "suite/dog_assets/", "blender/mujoco_exporter/doc/")
(wheel,) = glob.glob(".whl/dm_control-*.whl")
slim = wheel + ".slim"
with zipfile.ZipFile(wheel) as source, zipfile.ZipFile(slim, "w", zipfile.ZIP_DEFLATED) as target:
    for item in source.infolist():
        if not any(part in item.filename for part in unused):
            target.writestr(item, source.read(item))
os.replace(slim, wheel)  # its RECORD still lists the dropped files: pip does not check them on install
PY
du -sh .whl
