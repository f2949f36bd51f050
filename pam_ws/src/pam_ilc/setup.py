from glob import glob

from setuptools import find_packages, setup

package_name = "pam_ilc"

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
    description="Error-tracking barrier neuro-adaptive ILC (29)-(46), the PD-ILC (76) and PID (77) baselines, the weight store and the 1 kHz ILC node.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "ilc_node = pam_ilc.ilc_node:main",
    ]},
)
