from setuptools import find_packages, setup

package_name = "pam_hardware"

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
    description="The plant's device side, ROS-free: the device backend interface, the plant-side duties (PlantSide), the simulator, serial line and fault-injecting backends, the fake device on a pty.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "pam_fake_device = pam_hardware.fake_device:main",
            "pam_line_floor = pam_hardware.line_floor:main",
        ],
        # the built-in device backends, found by name as any other package's (pam_core.plugins)
        "pam_ws.backends": [
            "sim = pam_hardware.sim_backend:SimBackend",
            "serial_line = pam_hardware.serial_line:SerialLineBackend",
        ],
    },
)
