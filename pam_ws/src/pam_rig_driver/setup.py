from setuptools import find_packages, setup

package_name = "pam_rig_driver"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/rig_driver.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="Driver template for a real PAM rig over a pluggable device backend (serial line protocol).",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "rig_driver_node = pam_rig_driver.driver_node:main",
        "pam_fake_device = pam_hardware.fake_device:main",
    ]},
)
