from setuptools import find_packages, setup

package_name = "pam_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["profiles/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml", "pam_ros/profiles/fastdds_loopback_udp.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="ROS shell helpers shared by the pam_ws nodes: validated parameter tables, the nodes' main(), /diagnostics, per-run ROS domains.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
    ]},
)
