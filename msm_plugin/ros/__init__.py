"""ROS 2 node (``msm-ros2``): segments the colour + aligned depth of an RGB-D camera driver and
publishes label, overlay, confidence and object topics.

Needs the ``ros`` extra (``pip install -e ".[ros]"``: rclpy and the message packages as
wheels, no sourced ROS setup). Only this subpackage imports rclpy; the rest of msm_plugin
imports without ROS. The modules: ``images`` (sensor_msgs/Image <-> numpy), ``pairing``
(colour/depth by stamp, the queue of one), ``objects`` (the per-object JSON and markers),
``node`` (SegmentationNode and main)."""
