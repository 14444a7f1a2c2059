<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wta_pruner</name>
  <version>0.1.0</version>
  <description>
    Prunes the 64-mode forecasts of winner-take-all trained motion forecasters to the few
    modes a planner can afford: greedy, NMS or probability-weighted merging, with an
    optional one-step-EM probability head.
  </description>
  <maintainer email="dev@wta-pruner.invalid">wta_pruner developers</maintainer>
  <license>Apache-2.0</license>

  <!-- What the node needs at run time (wta_pruner/pruner/, wta_pruner/ros/, launch/):
       exec_depend. What only the tools, the workbench and the tests import: test_depend,
       so that `rosdep install -t exec` on a vehicle brings neither torch nor MCAP.
       Every key is a ROS package of Jazzy or a key of rosdep/python.yaml in
       ros/rosdistro; test/test_dependencies.py holds the imports against both lists. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>wta_pruner_msgs</exec_depend>
  <!-- PredictedObjects in and out (input_type / output_type); released for Jazzy, and
       imported only when a node is asked for it, so the package runs without it. -->
  <exec_depend>autoware_perception_msgs</exec_depend>
  <!-- launch/wta_pruner.launch.py, launch/wta_pruner_managed.launch.py -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- Merging, the EM head and the codecs, compiled (numba's cache: no compile at a
       restart). -->
  <exec_depend>python3-numba</exec_depend>

  <!-- Tools: training the EM head and the reference forecaster, convert-head. -->
  <test_depend>python3-torch</test_depend>
  <!-- MCAP logs: mcap-ros2-support (pip) brings mcap. -->
  <test_depend>mcap-ros2-support</test_depend>
  <test_depend>python3-matplotlib</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-xdist</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
