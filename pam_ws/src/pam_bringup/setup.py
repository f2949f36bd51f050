from setuptools import find_packages, setup

package_name = "pam_bringup"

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
    description="Bring-up without launch: start/stop of the three PAM nodes, the pam_experiment command (realtime and lockstep), and the loop benchmark.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "pam_experiment = pam_bringup.experiment:main",
        "pam_loop_bench = pam_bringup.bench:main",
        "pam_soak = pam_bringup.soak:main",
        "pam_conformance_bench = pam_bringup.conformance_bench:main",
        "pam_plant_period_bench = pam_bringup.plant_period_bench:main",
        "pam_floor_plant = pam_bringup.floor:plant_main",
        "pam_floor_controller = pam_bringup.floor:controller_main",
    ]},
)
