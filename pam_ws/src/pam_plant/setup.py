from glob import glob

from setuptools import find_packages, setup

package_name = "pam_plant"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="The plant-side node plant_node over a device backend (pam_hardware): the simulator (lockstep capable), the serial line rig template, the fault injector.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "plant_node = pam_plant.plant_node:main",
    ]},
)
