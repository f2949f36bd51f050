from glob import glob

from setuptools import find_packages, setup

package_name = "pam_reference"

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
    description="Iteration-dependent reference trajectories (74)-(75) and user sets, and the trial-lifecycle node.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "reference_node = pam_reference.reference_node:main",
    ]},
)
