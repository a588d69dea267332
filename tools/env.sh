# Source this to use the project's environment in a shell:  source tools/env.sh
# It puts the virtualenv and the colcon-built c3jepa_msgs on the paths ROS 2 looks at.
_c3_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
_c3_venv=${C3JEPA_VENV:-$_c3_root/.venv}
_c3_msgs=$_c3_root/install/c3jepa_msgs
export VIRTUAL_ENV=$_c3_venv
export PATH=$_c3_venv/bin:$PATH
export AMENT_PREFIX_PATH=$_c3_msgs:$_c3_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}
export LD_LIBRARY_PATH=$_c3_msgs/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
export PYTHONPATH=$_c3_msgs/lib/python3.11/site-packages:$_c3_root${PYTHONPATH:+:$PYTHONPATH}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
export MUJOCO_GL=${MUJOCO_GL:-egl}
unset _c3_root _c3_venv _c3_msgs
