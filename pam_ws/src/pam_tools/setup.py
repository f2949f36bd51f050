from setuptools import find_packages, setup

package_name = "pam_tools"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="Tools for a running stack: pam_ros2 (the ros2 node/topic/service/param/action/interface verbs) and "
                "pam_topic (the same topic verbs under their old name), modelled on ros2cli.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "pam_topic = pam_tools.topic:main",
        "pam_ros2 = pam_tools.ros2:main",
    ]},
)
