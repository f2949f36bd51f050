"""The learning controller, ROS-free: error tracking, RBF, controllers, trial record, safety, weights."""
